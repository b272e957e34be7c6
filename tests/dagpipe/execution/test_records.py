"""Every run's record (dagpipe/cache/runs.py, dagpipe/execution/records.py) and ``dagpipe runs``: what a record
holds, that records are never rewritten and concurrent runs each keep theirs, that a run's outputs stay
reachable by its id after later runs replaced them, and ``diff``/``report`` by id."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

import dagpipe
from dagpipe.cache.runs import RUN_ID, RunRecords
from dagpipe.cli import main
from dagpipe.errors import CacheError, InputError, StageError
from tests.conftest import ROOT, write
from tests.dagpipe.model.test_graph_files import CHAIN as TOY_CHAIN

CHAIN = TOY_CHAIN + "metrics: summary\n"  # the run's metrics: the summary's
DATASET = CHAIN.replace("make: {stage: toy_make, config: {n: 16}}", "make: {stage: toy_make, config: {sizes: [4, 8, 16]}}").replace(
    "name: chain", "name: sizes"
)


@pytest.fixture
def chain(tmp_path: Path) -> Path:
    return write(tmp_path / "chain.yaml", CHAIN)


def _cli_json(capsys, *argv: str) -> dict:
    assert main([*argv, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


class TestRecord:
    def test_a_run_keeps_what_it_was(self, chain, cache_dir, tmp_path):
        graph = dagpipe.load_graph(chain, overrides={"scale.factor": 5})
        result = dagpipe.run(graph, cache=cache_dir, out_dir=tmp_path / "out")
        assert result.run_id is not None and RUN_ID.match(result.run_id)
        assert json.loads((tmp_path / "out" / "run.json").read_text())["run_id"] == result.run_id
        record = dagpipe.open_cache(cache_dir).runs.get(result.run_id)
        assert record["kind"] == "run" and record["graph"] == "chain" and record["status"] == "ok"
        assert record["set"] == {"scale.factor": 5.0}
        assert record["nodes"]["scale"]["config"]["factor"] == 5.0
        assert [s["id"] for s in record["stages"]] == ["make", "scale", "clip", "summary"]
        assert all(s["key"] == result.keys[s["id"]] for s in record["stages"])
        assert record["metrics"] == result.metrics
        assert record["outputs"]["summary"]["key"] == result.keys["summary"]
        assert {"numpy", "dagpipe", "python"} <= set(record["versions"])
        # the project is a git checkout: its commit is recorded (dirty or not, as it is)
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
        assert any(c["commit"] == head and isinstance(c["dirty"], bool) for c in record["code"])

    def test_a_failed_run_is_recorded_with_its_error(self, tmp_path, cache_dir):
        graph_file = write(
            tmp_path / "fails.yaml",
            "name: fails\nnodes:\n  make: {stage: toy_make}\n  fail: {stage: toy_fail, inputs: {numbers: make}, config: {message: kaput}}\n",
        )
        with pytest.raises(StageError):
            dagpipe.run(dagpipe.load_graph(graph_file), cache=cache_dir)
        (record,) = dagpipe.open_cache(cache_dir).runs.records()
        assert record["status"] == "failed" and "kaput" in record["error"]
        assert [s["status"] for s in record["stages"]][0] == "ran"

    def test_the_log_is_kept_beside_the_record(self, cache_dir, tmp_path, capsys):
        graph_file = write(
            tmp_path / "warns.yaml",
            "name: warns\nnodes:\n  make: {stage: toy_make}\n  noisy: {stage: toy_warn, inputs: {numbers: make}, config: {message: odd input}}\n",
        )
        result = dagpipe.run(dagpipe.load_graph(graph_file), cache=cache_dir)
        records = dagpipe.open_cache(cache_dir).runs
        said = records.log(result.run_id[:15])
        assert "WARNING" in said and "odd input" in said
        assert main(["runs", "log", result.run_id, "--cache", str(cache_dir)]) == 0
        assert capsys.readouterr().out == said

    def test_a_dataset_an_ablation_and_a_tuning_keep_one_record_each(self, tmp_path, cache_dir, capsys):
        dataset = write(tmp_path / "sizes.yaml", DATASET)
        assert main(["run", str(dataset), "--cache", str(cache_dir), "--out", str(tmp_path / "o1"), "-q"]) == 0
        spec = write(
            tmp_path / "spec.yaml",
            f"name: factors\nbase: {tmp_path / 'chain.yaml'}\nsweeps:\n  - scale.factor: [2, 4]\n",
        )
        write(tmp_path / "chain.yaml", CHAIN)
        assert main(["ablate", str(spec), "--cache", str(cache_dir), "--out", str(tmp_path / "o2"), "-q"]) == 0
        kinds = [(r["kind"], r["graph"]) for r in dagpipe.open_cache(cache_dir).runs.records()]
        assert kinds == [("frames", "sizes"), ("ablation", "factors")]
        frames, ablation = dagpipe.open_cache(cache_dir).runs.records()
        assert [f["name"] for f in frames["frames"]] == ["n4", "n8", "n16"] and frames["aggregate"]["count"]["mean"] == pytest.approx(
            28 / 3
        )
        assert [v["name"] for v in ablation["variants"]] == ["base", "factor=2", "factor=4"]
        assert all(v["outputs"] for v in ablation["variants"])


class TestStore:
    def test_a_record_is_never_rewritten(self, tmp_path):
        runs = RunRecords(tmp_path / "runs")
        runs.add({"id": "20261225-120000.000-abcdef", "graph": "g", "kind": "run"}, "said\n")
        with pytest.raises(CacheError):
            runs.add({"id": "20261225-120000.000-abcdef", "graph": "other", "kind": "run"})
        assert runs.get("20261225-120000.000-abcdef")["graph"] == "g" and runs.log("20261225-1200") == "said\n"
        assert not list((tmp_path / "runs").glob(".*partial"))
        with pytest.raises(ValueError):
            runs.add({"id": "../../etc/passwd"})

    def test_an_unknown_or_ambiguous_reference_says_so(self, tmp_path):
        runs = RunRecords(tmp_path / "runs")
        for suffix in ("aaaaaa", "aaaaab"):
            runs.add({"id": f"20261225-120000.000-{suffix}", "graph": "g", "kind": "run"})
        with pytest.raises(InputError, match="names 2 runs"):
            runs.get("20261225-120000.000-aaaa")
        with pytest.raises(InputError, match="no run"):
            runs.get("20250101")
        assert runs.get("20261225-120000.000-aaaaab")["id"].endswith("aaaaab")

    def test_concurrent_runs_each_keep_their_record(self, chain, cache_dir):
        code = (
            "import dagpipe, sys\n"
            f"g = dagpipe.load_graph({str(chain)!r}, overrides={{'make.seed': int(sys.argv[1])}})\n"
            f"print(dagpipe.run(g, cache={str(cache_dir)!r}).run_id)\n"
        )
        procs = [
            subprocess.Popen([sys.executable, "-c", code, str(seed)], cwd=ROOT, stdout=subprocess.PIPE, text=True) for seed in range(4)
        ]
        ids = [p.communicate(timeout=300)[0].strip() for p in procs]
        assert all(p.returncode == 0 for p in procs)
        assert sorted(ids) == dagpipe.open_cache(cache_dir).runs.ids()


class TestCommands:
    def test_ls_filters_by_graph_time_and_metric(self, chain, cache_dir, tmp_path, capsys):
        other = write(tmp_path / "other.yaml", CHAIN.replace("name: chain", "name: other"))
        for factor in (1, 3):
            assert main(["run", str(chain), "--cache", str(cache_dir), "--set", f"scale.factor={factor}", "-q"]) == 0
        assert main(["run", str(other), "--cache", str(cache_dir), "-q"]) == 0
        capsys.readouterr()
        every = _cli_json(capsys, "runs", "ls", "--cache", str(cache_dir))["runs"]
        assert [r["graph"] for r in every] == ["chain", "chain", "other"]
        assert len(_cli_json(capsys, "runs", "ls", "--cache", str(cache_dir), "--graph", "chain")["runs"]) == 2
        assert len(_cli_json(capsys, "runs", "ls", "--cache", str(cache_dir), "--since", "1h")["runs"]) == 3
        sums = [r["sum"] for r in _cli_json(capsys, "runs", "ls", "--cache", str(cache_dir), "--graph", "chain", "--metric", "sum")["runs"]]
        big = _cli_json(capsys, "runs", "ls", "--cache", str(cache_dir), "--graph", "chain", "--where", f"sum>{min(sums)}")["runs"]
        assert [r["sum"] for r in big] == [max(sums)]
        assert main(["runs", "ls", "--cache", str(cache_dir), "--where", "sum~3"]) == 2
        assert "metric, a comparison and a number" in capsys.readouterr().err
        # a metric no listed run has: a filter on it would list nothing, a column would be blank, without a word
        assert main(["runs", "ls", "--cache", str(cache_dir), "--where", "summ>0"]) == 2
        said = capsys.readouterr().err
        assert "no run listed has a metric 'summ'" in said and "did you mean 'sum'" in said and "field 'where'" in said
        assert main(["runs", "ls", "--cache", str(cache_dir), "--metric", "avg_gt_branch_mae_mm"]) == 2
        assert "field 'metric'" in capsys.readouterr().err
        assert main(["runs", "ls", "--cache", str(cache_dir), "--last", "0"]) == 2
        assert main(["runs", "show", every[0]["id"], "--cache", str(cache_dir)]) == 0
        shown = capsys.readouterr().out
        assert f"run {every[0]['id']}: run of chain, ok" in shown and "set: scale.factor = 1.0" in shown

    def test_a_run_stays_reachable_after_later_runs_replace_its_outputs(self, chain, cache_dir, tmp_path, capsys):
        out = tmp_path / "out"
        first = dagpipe.run(dagpipe.load_graph(chain), cache=cache_dir, out_dir=out)
        before = (out / "summary.json").read_bytes()
        dagpipe.run(dagpipe.load_graph(chain, overrides={"scale.factor": 7}), cache=cache_dir, out_dir=out)
        assert (out / "summary.json").read_bytes() != before
        again = tmp_path / "again"
        assert main(["runs", "export", first.run_id, "--cache", str(cache_dir), "--out", str(again)]) == 0
        assert (again / "summary.json").read_bytes() == before
        assert json.loads((again / "run.json").read_text())["run_id"] == first.run_id
        # its entries removed from the cache: said, naming the output
        for entry in (cache_dir / "entries").iterdir():
            subprocess.run(["rm", "-rf", str(entry)], check=True)
        assert main(["runs", "export", first.run_id, "--cache", str(cache_dir), "--out", str(tmp_path / "gone")]) != 0
        err = capsys.readouterr().err
        assert "is no longer in the cache" in err and "cannot write" not in err

    def test_diff_and_report_take_run_ids(self, chain, cache_dir, tmp_path, capsys):
        a = dagpipe.run(dagpipe.load_graph(chain), cache=cache_dir, out_dir=tmp_path / "out").run_id
        b = dagpipe.run(dagpipe.load_graph(chain, overrides={"scale.factor": 5}), cache=cache_dir, out_dir=tmp_path / "out").run_id
        assert main(["diff", b, "--cache", str(cache_dir)]) == 0  # against the run of its graph before it
        alone = capsys.readouterr().out
        assert main(["diff", a, b, "--cache", str(cache_dir)]) == 0
        both = capsys.readouterr().out
        assert alone == both and "scale.factor: 3 -> 5" in both and f"chain@{a} -> chain@{b}" in both
        assert main(["diff", a, "--cache", str(cache_dir)]) == 2
        assert "first recorded run of chain" in capsys.readouterr().err
        page = tmp_path / "report.html"
        assert main(["report", a, b, "--cache", str(cache_dir), "-o", str(page)]) == 0
        html = page.read_text()
        assert f"chain@{a}" in html and f"chain@{b}" in html


def test_with_an_object_store_every_machine_sees_every_run(chain, tmp_path):
    """A record is created in the object store too: another machine's local cache in front of the same store
    lists the run and reads its record and log."""
    url = f"memory://{tmp_path.name}/shared"
    here = dagpipe.Cache.layered(tmp_path / "here", url)
    run_id = dagpipe.run(dagpipe.load_graph(chain), cache=here).run_id
    there = dagpipe.Cache.layered(tmp_path / "there", url)
    assert there.runs.ids() == [run_id]
    assert there.runs.get(run_id)["graph"] == "chain" and there.runs.log(run_id) == here.runs.log(run_id)


def test_a_read_only_cache_keeps_no_record_and_names_none(chain, cache_dir, tmp_path):
    dagpipe.run(dagpipe.load_graph(chain), cache=cache_dir)
    before = dagpipe.open_cache(cache_dir).runs.ids()
    result = dagpipe.run(dagpipe.load_graph(chain), cache=dagpipe.Cache.local(cache_dir, read_only=True), out_dir=tmp_path / "out")
    assert result.run_id is None and json.loads((tmp_path / "out" / "run.json").read_text())["run_id"] is None
    assert dagpipe.open_cache(cache_dir).runs.ids() == before


def test_a_record_that_cannot_be_kept_never_fails_the_run(chain, cache_dir, monkeypatch, caplog):
    def full(self, record, log=""):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(RunRecords, "add", full)
    result = dagpipe.run(dagpipe.load_graph(chain), cache=cache_dir)
    assert result.run_id is None and set(result.status.values()) == {"ran"}
    assert any("could not be kept" in r.getMessage() and "No space left" in r.getMessage() for r in caplog.records)


def test_the_fields_set_are_kept_as_written(cache_dir, capsys):
    graph = dagpipe.load_graph(ROOT / "graphs" / "v6.yaml", overrides={"stereo.scale": 0.25, "guided_filter.radius": 6})
    from dagpipe.execution.records import command_line_fields

    assert command_line_fields(graph) == {"stereo.scale": 0.25, "guided_filter.radius": 6}
    assert graph.nodes["guided_filter"].config.radius == 2  # what the stage gets at a quarter of the width


def test_a_graph_run_on_a_pool_is_recorded_as_a_graphs_run(chain, cache_dir, tmp_path, capsys):
    """One graph on ``--executor processes`` runs as a single frame, and is recorded as any graph's run: its
    stages and outputs at the top, exported into the folder itself, compared by ``diff``."""
    out = tmp_path / "out"
    assert main(["run", str(chain), "--cache", str(cache_dir), "--out", str(out), "-q", "--executor", "processes", "--workers", "1"]) == 0
    record = dagpipe.open_cache(cache_dir).runs.get("latest")
    assert record["kind"] == "run" and "frames" not in record
    assert [s["id"] for s in record["stages"]] == ["make", "scale", "clip", "summary"] and "summary" in record["outputs"]
    again = tmp_path / "again"
    assert main(["runs", "export", "latest", "--cache", str(cache_dir), "--out", str(again)]) == 0
    assert (again / "summary.json").read_bytes() == (out / "summary.json").read_bytes()
    assert main(["run", str(chain), "--cache", str(cache_dir), "-q", "--set", "scale.factor=5"]) == 0
    assert main(["diff", "latest", "--cache", str(cache_dir)]) == 0
    assert "scale.factor: 3 -> 5" in capsys.readouterr().out
