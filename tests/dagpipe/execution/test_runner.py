from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import dagpipe
from dagpipe.cli import main
from dagpipe.errors import StageError
from tests.conftest import write
from tests.dagpipe.model.test_graph_files import CHAIN

ROOT = Path(__file__).resolve().parents[3]


@pytest.fixture
def chain(tmp_path: Path) -> Path:
    return write(tmp_path / "chain.yaml", CHAIN)


def _damage(cache_dir: Path, key: str) -> None:
    """Flip a byte in the middle of one chunk of the entry ``key``."""
    entry = dagpipe.open_store(cache_dir).lookup(key)
    chunk = next(p for p in entry.path.rglob("c/*") if p.is_file())
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0x55
    chunk.write_bytes(bytes(data))


def run_json(capsys, *argv: str) -> dict:
    assert main(["run", *argv, "--json", "-q"]) == 0
    return json.loads(capsys.readouterr().out)


class TestRun:
    def test_incremental_runs_and_reasons(self, chain, cache_dir, tmp_path, capsys):
        out = str(tmp_path / "out")
        first = run_json(capsys, str(chain), "--cache", str(cache_dir), "--out", out)
        assert [s["status"] for s in first["stages"]] == ["ran"] * 4
        assert first["graph"] == "chain" and first["out_dir"] == out
        again = run_json(capsys, str(chain), "--cache", str(cache_dir), "--out", out)
        assert [s["status"] for s in again["stages"]] == ["cached"] * 4
        changed = run_json(capsys, str(chain), "--cache", str(cache_dir), "--out", out, "--set", "scale.factor=4")
        status = {s["id"]: s for s in changed["stages"]}
        assert [status[n]["status"] for n in ("make", "scale", "clip", "summary")] == ["cached", "ran", "ran", "ran"]
        assert status["scale"]["reason"] == "config factor: 3.0 -> 4.0"
        assert status["clip"]["reason"] == "input 'numbers' changed (from 'scale')"

    def test_early_cutoff(self, chain, cache_dir, capsys):
        run_json(capsys, str(chain), "--cache", str(cache_dir))
        # the values are ~N(0, 3): a larger clip limit leaves them bit-identical
        result = run_json(capsys, str(chain), "--cache", str(cache_dir), "--set", "clip.limit=1000")
        assert {s["id"]: s["status"] for s in result["stages"]} == {"make": "cached", "scale": "cached", "clip": "ran", "summary": "cached"}

    def test_python_api(self, chain, cache_dir):
        graph = dagpipe.load_graph(chain, overrides={"make.n": 5})
        result = dagpipe.run(graph, cache=cache_dir)
        assert result.status == {"make": "ran", "scale": "ran", "clip": "ran", "summary": "ran"}
        assert set(result.seconds) == set(result.status)
        scaled = np.asarray(result.output("scale"))
        np.testing.assert_allclose(scaled, np.asarray(result.output("make")) * 3)
        assert result.output("summary").values["count"] == 5
        cached = dagpipe.run(graph, cache=cache_dir)
        assert set(cached.status.values()) == {"cached"}
        np.testing.assert_array_equal(np.asarray(cached.output("scale")), scaled)

    def test_targets(self, chain, cache_dir, capsys):
        result = run_json(capsys, str(chain), "--cache", str(cache_dir), "--target", "scale")
        assert [s["id"] for s in result["stages"]] == ["make", "scale"]

    def test_outputs_written(self, chain, cache_dir, tmp_path, capsys):
        out = tmp_path / "o"
        run_json(capsys, str(chain), "--cache", str(cache_dir), "--out", str(out))
        assert json.loads((out / "run.json").read_text())["graph"] == "chain"
        assert (out / "summary.json").exists()

    def test_stage_failure_exit_1(self, tmp_path, cache_dir, capsys):
        path = write(
            tmp_path / "f.yaml",
            "nodes:\n  make: {stage: toy_make}\n  fail: {stage: toy_fail, inputs: {numbers: make}, config: {message: kaput}}\n",
        )
        assert main(["run", str(path), "--cache", str(cache_dir), "-q"]) == 1
        err = capsys.readouterr().err
        assert "node 'fail' (stage 'toy_fail') failed: RuntimeError: kaput" in err
        assert "Traceback" not in err
        # what ran before the failure is kept
        assert main(["run", str(path), "--cache", str(cache_dir), "--target", "make", "--json", "-q"]) == 0
        assert json.loads(capsys.readouterr().out)["stages"][0]["status"] == "cached"

    def test_invalid_graph_exit_2_leaves_cache_untouched(self, tmp_path, cache_dir, chain, capsys):
        run_json(capsys, str(chain), "--cache", str(cache_dir))
        before = sorted((p.relative_to(cache_dir), p.stat().st_size) for p in cache_dir.rglob("*") if p.is_file())
        assert main(["run", str(chain), "--cache", str(cache_dir), "--set", "scale.factor=-1"]) == 2
        assert "field 'factor'" in capsys.readouterr().err
        after = sorted((p.relative_to(cache_dir), p.stat().st_size) for p in cache_dir.rglob("*") if p.is_file())
        assert before == after

    def test_corrupt_entry_is_recomputed(self, chain, cache_dir, capsys):
        first = dagpipe.run(dagpipe.load_graph(chain), cache=cache_dir)
        expected = np.asarray(first.output("clip"))
        _damage(cache_dir, first.keys["scale"])
        # scale's output is read only because clip must run again
        result = dagpipe.run(dagpipe.load_graph(chain, {"clip.limit": 2.0}), cache=cache_dir)
        assert result.status["scale"] == "ran"
        assert "corrupt" in result.reports["scale"].reason
        again = dagpipe.run(dagpipe.load_graph(chain), cache=cache_dir)
        np.testing.assert_array_equal(np.asarray(again.output("clip")), expected)

    def test_run_json_says_what_the_export_recomputed(self, tmp_path, chain, cache_dir):
        """An output first read by the export, its entry corrupt, is recomputed there: run.json says it ran."""
        out = tmp_path / "out"
        first = dagpipe.run(dagpipe.load_graph(chain), cache=cache_dir, targets=["clip"], out_dir=out)
        _damage(cache_dir, first.keys["clip"])
        (out / ".dagpipe-outputs.json").unlink()  # so that the export reads clip again
        again = dagpipe.run(dagpipe.load_graph(chain), cache=cache_dir, targets=["clip"], out_dir=out)
        assert again.status["clip"] == "ran"
        written = {s["id"]: (s["status"], s.get("reason")) for s in json.loads((out / "run.json").read_text())["stages"]}
        assert written["clip"] == ("ran", again.reports["clip"].reason)
        assert "corrupt" in written["clip"][1]


class TestStageWarnings:
    """What a stage logs as a warning is kept with its entry: reported located, in run.json, and again when cached."""

    GRAPH = "name: warned\nnodes:\n  make: {stage: toy_make}\n  warn: {stage: toy_warn, inputs: {numbers: make}, config: {message: suspicious}}\n"

    def test_reported_at_the_node_and_repeated_from_the_cache(self, tmp_path, cache_dir, capsys):
        graph = write(tmp_path / "g.yaml", self.GRAPH)
        for status in ("ran", "cached"):
            assert main(["run", str(graph), "--cache", str(cache_dir), "--out", str(tmp_path / "out"), "--json", "-q"]) == 0
            captured = capsys.readouterr()
            stages = {s["id"]: s for s in json.loads(captured.out)["stages"]}
            assert stages["warn"]["status"] == status and stages["warn"]["warnings"] == ["suspicious (8 numbers)"]
            assert "warnings" not in stages["make"]
            assert captured.err.count("warned: node 'warn' (stage 'toy_warn'): suspicious (8 numbers)") == 1
        recorded = json.loads((tmp_path / "out" / "run.json").read_text())
        assert [s.get("warnings") for s in recorded["stages"]] == [None, ["suspicious (8 numbers)"]]

    def test_python_api(self, tmp_path, cache_dir):
        result = dagpipe.run(dagpipe.load_graph(write(tmp_path / "g.yaml", self.GRAPH)), cache=cache_dir)
        assert result.warnings == {"warn": ("suspicious (8 numbers)",)}

    def test_a_library_warning_is_the_node_s_not_raw_stderr(self, tmp_path, cache_dir, capsys):
        """``warnings.warn`` in a stage (torch's UserWarning) is reported as the node's, never bare."""
        import warnings

        graph = write(tmp_path / "g.yaml", self.GRAPH.replace("message: suspicious", "message: from a library, via: warnings"))
        assert main(["run", str(graph), "--cache", str(cache_dir), "-q"]) == 0
        err = capsys.readouterr().err
        assert err.count("warned: node 'warn' (stage 'toy_warn'): UserWarning: from a library (8 numbers)") == 1, err
        assert "toy_stages.py" not in err  # not Python's own "file:line: UserWarning" form
        assert warnings.showwarning is not None and warnings.showwarning.__module__ == "warnings"  # put back
        result = dagpipe.run(dagpipe.load_graph(graph), cache=cache_dir)
        assert result.warnings == {"warn": ("UserWarning: from a library (8 numbers)",)}
        # Python shows a warning once per place and process: each entry computed here must still record it
        for seed in (1, 2, 3):
            again = dagpipe.run(dagpipe.load_graph(graph, {"make.seed": seed}), cache=cache_dir)
            assert again.status["warn"] == "ran" and again.warnings == {"warn": ("UserWarning: from a library (8 numbers)",)}

    def test_warnings_from_threads_the_stage_starts_are_its_own(self, tmp_path, cache_dir):
        graph = write(tmp_path / "g.yaml", self.GRAPH.replace("message: suspicious", "message: odd, via: thread"))
        result = dagpipe.run(dagpipe.load_graph(graph), cache=cache_dir)
        assert sorted(result.warnings["warn"]) == ["RuntimeWarning: odd in a thread", "odd logged in a thread"]

    def test_the_users_filters_still_hold_inside_a_stage(self, tmp_path, cache_dir):
        import warnings

        graph = write(tmp_path / "g.yaml", self.GRAPH.replace("message: suspicious", "message: from a library, via: warnings"))
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="from a library", category=UserWarning)
            result = dagpipe.run(dagpipe.load_graph(graph), cache=cache_dir)
            assert result.warnings == {}
            warnings.filterwarnings("error", message="from a library", category=UserWarning)
            with pytest.raises(StageError, match="from a library"):
                dagpipe.run(dagpipe.load_graph(graph, {"make.seed": 5}), cache=cache_dir)

    def test_strict_makes_a_warning_an_error(self, tmp_path, cache_dir, capsys):
        graph = write(tmp_path / "g.yaml", self.GRAPH)
        assert main(["run", str(graph), "--cache", str(cache_dir), "--out", str(tmp_path / "out"), "-q", "--strict"]) == 2
        assert "--strict: the stages warned 1 time" in capsys.readouterr().err
        assert (tmp_path / "out" / "run.json").is_file()  # the outputs are written all the same
        quiet = write(tmp_path / "q.yaml", "nodes:\n  make: {stage: toy_make}\n")
        assert main(["run", str(quiet), "--cache", str(cache_dir), "-q", "--strict"]) == 0


class TestPlan:
    def test_plan_explains_without_running(self, chain, cache_dir, capsys):
        assert main(["plan", str(chain), "--cache", str(cache_dir)]) == 0
        assert "never run in this cache" in capsys.readouterr().out
        run_json(capsys, str(chain), "--cache", str(cache_dir))
        before = sorted(p for p in cache_dir.rglob("*") if p.is_file())
        assert main(["plan", str(chain), "--cache", str(cache_dir), "--set", "scale.factor=7", "--json"]) == 0
        stages = {s["id"]: s for s in json.loads(capsys.readouterr().out)["stages"]}
        assert stages["make"]["status"] == "cached"
        assert stages["scale"]["status"] == "would run" and stages["scale"]["reason"] == "config factor: 3.0 -> 7.0"
        assert stages["clip"]["status"] == "would run?"
        assert sorted(p for p in cache_dir.rglob("*") if p.is_file()) == before

    def test_a_plan_is_the_run_s_loop_and_changes_nothing(self, chain, cache_dir):
        """The plan goes through the scheduler as a run does: the statuses it predicts are the ones the run
        then has, and a corrupt entry is reported, not discarded (the run discards it)."""
        first = dagpipe.run(dagpipe.load_graph(chain), cache=cache_dir)
        edited = dagpipe.load_graph(chain, {"clip.limit": 0.5})
        metadata = dagpipe.open_store(cache_dir).lookup(first.keys["scale"]).path / "zarr.json"
        metadata.write_text("{not json")  # scale's entry is damaged
        files = sorted((p, p.stat().st_size) for p in cache_dir.rglob("*") if p.is_file())
        planned = {r.id: r for r in dagpipe.plan(edited, cache=cache_dir)}
        assert sorted((p, p.stat().st_size) for p in cache_dir.rglob("*") if p.is_file()) == files  # nothing written, nothing removed
        assert planned["scale"].status == "would run" and planned["scale"].reason.startswith("its cache entry is corrupt")
        assert planned["clip"].status == "would run?" and planned["make"].status == "cached"
        result = dagpipe.run(edited, cache=cache_dir)
        assert {n: "ran" if r.status.startswith("would run") else r.status for n, r in planned.items()} == result.status


class TestCacheCommands:
    def test_ls_du_gc(self, chain, cache_dir, capsys):
        run_json(capsys, str(chain), "--cache", str(cache_dir))
        assert main(["cache", "ls", "--cache", str(cache_dir), "--json"]) == 0
        entries = json.loads(capsys.readouterr().out)["entries"]
        assert sorted(e["node"] for e in entries) == ["clip", "make", "scale", "summary"]
        assert main(["cache", "du", "--cache", str(cache_dir), "--json"]) == 0
        assert json.loads(capsys.readouterr().out)["stages"]["toy_make"]["entries"] == 1
        assert main(["cache", "gc", "--cache", str(cache_dir), "--max-size", "0", "--json"]) == 0
        assert len(json.loads(capsys.readouterr().out)["removed"]) == 4
        assert main(["cache", "gc", "--cache", str(cache_dir)]) == 1


def _cli(*args: str, **kwargs) -> subprocess.Popen:
    env = {**os.environ, "DAGPIPE_PLUGINS": "tests.toy_stages", "PYTHONPATH": str(ROOT)}
    return subprocess.Popen(
        [sys.executable, "-m", "dagpipe", *args], cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kwargs
    )


class TestProcesses:
    @pytest.mark.slow
    def test_concurrent_runs_on_one_cache(self, chain, cache_dir, tmp_path):
        slow = write(
            tmp_path / "slow.yaml", f"extends: {chain}\nnodes:\n  scale: {{config: {{delay_s: 0.3}}}}\n  make: {{config: {{n: 200000}}}}\n"
        )
        procs = [_cli("run", str(slow), "--cache", str(cache_dir), "--out", str(tmp_path / f"o{i}"), "--json", "-q") for i in range(3)]
        results = [p.communicate(timeout=120) for p in procs]
        assert all(p.returncode == 0 for p in procs), [r[1] for r in results]
        metrics = [json.loads((tmp_path / f"o{i}" / "summary.json").read_text()) for i in range(3)]
        assert metrics[0] == metrics[1] == metrics[2]
        assert not list((cache_dir / "tmp").glob("*.partial"))

    @pytest.mark.slow
    def test_killed_run_resumes_with_identical_outputs(self, chain, cache_dir, tmp_path):
        slow = write(tmp_path / "slow.yaml", f"extends: {chain}\nnodes:\n  scale: {{config: {{delay_s: 2}}}}\n")
        proc = _cli("run", str(slow), "--cache", str(cache_dir))
        deadline = time.time() + 60
        while time.time() < deadline and not list((cache_dir / "entries").glob("*/*")):
            time.sleep(0.05)
        time.sleep(0.3)
        proc.send_signal(signal.SIGKILL)
        proc.communicate()
        resumed = _cli("run", str(slow), "--cache", str(cache_dir), "--json", "-q")
        out, err = resumed.communicate(timeout=120)
        assert resumed.returncode == 0, err
        status = {s["id"]: s["status"] for s in json.loads(out)["stages"]}
        assert status["make"] == "cached" and status["scale"] == "ran"
        clean = dagpipe.run(dagpipe.load_graph(slow), cache=tmp_path / "clean")
        resumed_result = dagpipe.run(dagpipe.load_graph(slow), cache=cache_dir)
        np.testing.assert_array_equal(np.asarray(resumed_result.output("clip")), np.asarray(clean.output("clip")))


class TestShow:
    def test_draws_a_png_coloured_by_status(self, chain, cache_dir, tmp_path, capsys):
        pytest.importorskip("matplotlib")
        run_json(capsys, str(chain), "--cache", str(cache_dir))
        png = tmp_path / "graph.png"
        assert main(["show", str(chain), "--cache", str(cache_dir), "--set", "clip.limit=2", "-o", str(png)]) == 0
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        from dagpipe.cache import open_cache

        assert open_cache(cache_dir).history.last_statuses("chain") == {"make": "ran", "scale": "ran", "clip": "ran", "summary": "ran"}
