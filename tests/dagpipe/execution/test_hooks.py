"""The one hook interface (dagpipe/execution/hooks.py): which events a run, a dataset, an ablation and a live
run tell, in what order; a hook that raises is said once and the run goes on; plugin hooks by name."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import pytest

import dagpipe
from dagpipe.cli import main
from dagpipe.errors import InputError
from dagpipe.execution.executors import run_frames
from dagpipe.execution.hooks import Hook, Hooks, load_hooks
from dagpipe.model.dataset import expand_frames
from dagpipe.studies.ablate import expand, load_spec, run_ablation
from tests.conftest import write
from tests.dagpipe.model.test_graph_files import CHAIN


class Heard(Hook):
    """Every event, as (event, what) in order."""

    def __init__(self) -> None:
        self.events: list[tuple[str, Any]] = []

    def run_started(self, run):
        self.events.append(("run_started", (run.kind, run.name, run.frames, run.stages)))

    def node(self, event):
        self.events.append(("node", (event.frame, event.report.id, event.report.status, event.index, event.total)))

    def frame_finished(self, outcome):
        self.events.append(("frame_finished", (outcome.name, outcome.ok)))

    def variant_finished(self, row):
        self.events.append(("variant_finished", row["name"]))

    def run_finished(self, record):
        self.events.append(("run_finished", (record["kind"], record["status"], record["id"])))

    def names(self) -> list[str]:
        return [e for e, _ in self.events]


@pytest.fixture
def chain(tmp_path: Path) -> Path:
    return write(tmp_path / "chain.yaml", CHAIN)


def test_a_run_tells_its_start_each_node_and_its_end_with_its_record(chain, cache_dir):
    heard = Heard()
    result = dagpipe.run(dagpipe.load_graph(chain), cache=cache_dir, hooks=heard)
    assert heard.events[0] == ("run_started", ("run", "chain", 1, 4))
    assert heard.events[-1] == ("run_finished", ("run", "ok", result.run_id))
    nodes = [what for event, what in heard.events if event == "node"]
    assert [(n, s) for _, n, s, _, _ in nodes] == [(n, s) for n in ("make", "scale", "clip", "summary") for s in ("running", "ran")]
    assert all(total == 4 for *_, total in nodes) and [i for _, _, s, i, _ in nodes if s == "ran"] == [1, 2, 3, 4]
    again = Heard()
    dagpipe.run(dagpipe.load_graph(chain), cache=cache_dir, hooks=[again])
    assert [s for e, (_, _, s, _, _) in ((e, w) for e, w in again.events if e == "node")] == ["cached"] * 4


def test_a_dataset_tells_each_frame_and_an_ablation_each_variant(tmp_path, cache_dir):
    dataset = write(tmp_path / "sizes.yaml", CHAIN.replace("{n: 16}", "{sizes: [4, 8]}").replace("name: chain", "name: sizes"))
    heard = Heard()
    run_frames(expand_frames(dagpipe.load_graph(dataset)), cache_dir, hooks=heard)
    assert heard.events[0] == ("run_started", ("frames", "sizes", 2, 8))
    assert [w for e, w in heard.events if e == "frame_finished"] == [("n4", True), ("n8", True)]
    assert heard.names()[-1] == "run_finished"
    write(tmp_path / "chain.yaml", CHAIN)
    spec = write(tmp_path / "spec.yaml", f"name: factors\nbase: {tmp_path / 'chain.yaml'}\nsweeps:\n  - scale.factor: [2, 4]\n")
    from dagpipe.model.registry import registry

    variants = expand(load_spec(spec), registry())
    studied = Heard()
    run_ablation(variants, dagpipe.open_cache(cache_dir), tmp_path / "out", hooks=studied, name="factors")
    assert studied.events[0] == ("run_started", ("ablation", "factors", 3, 12))
    assert [w for e, w in studied.events if e == "variant_finished"] == ["base", "factor=2", "factor=4"]
    assert studied.events[-1][0] == "run_finished" and studied.events[-1][1][:2] == ("ablation", "ok")
    assert studied.names().count("run_started") == 1  # the variants' frames are the ablation's, not runs of their own


class Broken(Hook):
    """Raises on the first node event; counts every event it hears."""

    def __init__(self) -> None:
        self.heard = 0

    def node(self, event):
        self.heard += 1
        raise RuntimeError("tracker down")

    def variant_finished(self, row):
        self.heard += 1

    def run_finished(self, record):
        self.heard += 1


def test_a_hook_that_raises_is_said_once_and_the_run_goes_on(chain, cache_dir, caplog):
    broken = Broken()
    heard = Heard()
    with caplog.at_level(logging.WARNING, logger="dagpipe"):
        result = dagpipe.run(dagpipe.load_graph(chain), cache=cache_dir, hooks=Hooks([broken, heard]))
    assert result.status == {n: "ran" for n in ("make", "scale", "clip", "summary")}
    assert broken.heard == 1 and heard.names()[-1] == "run_finished"
    said = [r.getMessage() for r in caplog.records if "tracker down" in r.getMessage()]
    assert len(said) == 1 and "hook Broken failed on node" in said[0]


def test_a_plugin_hook_is_chosen_by_name(chain, cache_dir, capsys, monkeypatch):
    with pytest.raises(InputError, match=r"no hook 'nosuch' \(installed: .*mlflow"):
        load_hooks(["nosuch"])
    assert load_hooks(["", " "]) == []
    assert [type(h).__name__ for h in load_hooks(["mlflow", " mlflow"])] == ["MlflowTracker"]  # once, however often named
    assert main(["run", str(chain), "--cache", str(cache_dir), "-q", "--hook", "nosuch"]) == 2
    assert "no hook 'nosuch'" in capsys.readouterr().err
    monkeypatch.setenv("DAGPIPE_HOOKS", "nosuch")
    assert main(["run", str(chain), "--cache", str(cache_dir), "-q"]) == 2


def test_a_live_run_tells_its_events_and_each_frame_is_a_run(tmp_path):
    """The Follower's events go to its hooks (the command line's printer is one), and each frame it runs is a
    run of its own, with its record."""
    from tests.dagpipe.execution.test_follow import _follower, _write

    class Live(Heard):
        def live(self, event):
            self.events.append(("live", (event.kind, event.frame)))

    heard = Live()
    folder, follower = _follower(tmp_path, hooks=heard)
    try:
        _write(folder, "f1", "1 2")
        _write(folder, "f2", "10")
        events = follower.look()
    finally:
        follower.close()
    assert [w for e, w in heard.events if e == "live"] == [(e.kind, e.frame) for e in events] == [("done", "f1"), ("done", "f2")]
    finished = [w for e, w in heard.events if e == "run_finished"]
    assert [k for k, _, _ in finished] == ["frames", "frames"]
    assert dagpipe.open_cache(tmp_path / "cache").runs.ids() == [i for _, _, i in finished]


class Interrupt(Hook):
    """Ctrl-C while the second node computes."""

    def node(self, event):
        if event.index == 2 and event.report.status == "running":
            raise KeyboardInterrupt


def test_an_interrupted_run_is_recorded_and_its_hooks_hear_the_end(chain, cache_dir, tmp_path):
    heard = Heard()
    with pytest.raises(KeyboardInterrupt):
        dagpipe.run(dagpipe.load_graph(chain), cache=cache_dir, hooks=[heard, Interrupt()])
    assert heard.events[-1][0] == "run_finished" and heard.events[-1][1][:2] == ("run", "failed")
    (record,) = dagpipe.open_cache(cache_dir).runs.records()
    assert record["status"] == "failed" and record["error"] == "interrupted"
    dataset = write(tmp_path / "sizes.yaml", CHAIN.replace("{n: 16}", "{sizes: [4, 8]}").replace("name: chain", "name: sizes"))
    frames = Heard()
    with pytest.raises(KeyboardInterrupt):
        run_frames(expand_frames(dagpipe.load_graph(dataset)), cache_dir, hooks=[frames, Interrupt()])
    assert frames.names().count("run_started") == frames.names().count("run_finished") == 1
    assert [r["kind"] for r in dagpipe.open_cache(cache_dir).runs.records()] == ["run", "frames"]


def test_a_failing_hook_in_an_ablation_is_said_once_and_left_out(tmp_path, cache_dir, caplog):
    broken = Broken()
    write(tmp_path / "chain.yaml", CHAIN)
    spec = write(tmp_path / "spec.yaml", f"name: factors\nbase: {tmp_path / 'chain.yaml'}\nsweeps:\n  - scale.factor: [2, 4]\n")
    from dagpipe.model.registry import registry

    heard = Heard()
    with caplog.at_level(logging.WARNING, logger="dagpipe"):
        run_ablation(expand(load_spec(spec), registry()), dagpipe.open_cache(cache_dir), tmp_path / "out", hooks=[broken, heard], name="f")
    assert broken.heard == 1 and heard.names().count("variant_finished") == 3
    assert len([r for r in caplog.records if "tracker down" in r.getMessage()]) == 1
