"""The live mode's loop (dagpipe.execution.follow.Follower) on a toy folder dataset: order, stillness, failures, memory."""

from __future__ import annotations

import json
import os
import time

import pytest

from dagpipe import load_graph
from dagpipe.cache.behind import WriteBehindStore
from dagpipe.cache.local import LocalZarrStore
from dagpipe.errors import GraphError, InputError
from dagpipe.execution.follow import Follower

GRAPH = """
name: live
nodes:
  source: {stage: toy_folder}
  total:
    stage: toy_running_sum
    inputs: {numbers: source}
    previous: {previous: total}
outputs: [total]
"""


def _follower(tmp_path, **options):
    (tmp_path / "live.yaml").write_text(GRAPH)
    folder = tmp_path / "camera"
    folder.mkdir(exist_ok=True)
    graph = load_graph(tmp_path / "live.yaml")
    return folder, Follower(graph, str(folder), tmp_path / "cache", tmp_path / "out", **{"settle_s": 0.0, **options})


def _write(folder, name, text, age_s=0.0):
    path = folder / f"{name}.txt"
    path.write_text(text)
    if age_s:
        then = time.time() - age_s
        os.utime(path, (then, then))


def _kinds(events):
    return [(e.kind, e.frame) for e in events]


def test_frames_run_in_order_each_on_the_state_before(tmp_path):
    folder, follower = _follower(tmp_path)
    _write(folder, "f1", "1 2")
    _write(folder, "f2", "10")
    assert _kinds(follower.look()) == [("done", "f1"), ("done", "f2")]
    assert follower._last.output("total").values.tolist() == [13.0, 2.0]
    _write(folder, "f3", "100")
    assert _kinds(follower.look()) == [("done", "f3")]
    assert follower._last.output("total").values.tolist() == [113.0, 3.0]
    follower.flush()
    assert (tmp_path / "out" / "dataset.json").is_file()


@pytest.mark.slow
def test_a_frame_runs_only_once_its_files_stood_still(tmp_path):
    folder, follower = _follower(tmp_path, settle_s=0.3)
    _write(folder, "f1", "1")
    assert follower.look() == []  # just written: it may still be growing
    _write(folder, "f1", "1 2")  # it was: the clock starts again
    time.sleep(0.2)
    assert follower.look() == []
    time.sleep(0.35)
    assert _kinds(follower.look()) == [("done", "f1")]
    assert follower._last.output("total").values.tolist() == [3.0, 1.0]


def test_a_bad_frame_is_said_once_and_tried_again_when_rewritten(tmp_path):
    folder, follower = _follower(tmp_path)
    _write(folder, "f1", "one")
    _write(folder, "f2", "2")
    events = follower.look()
    assert _kinds(events) == [("failed", "f1")] and "not numbers" in events[0].text
    assert follower.look() == [] and follower.failing == "f1"  # the same files: not retried, the frames after wait
    _write(folder, "f1", "1")
    assert _kinds(follower.look()) == [("done", "f1"), ("done", "f2")] and follower.failing is None


def test_frames_out_of_order_are_refused_and_deleted_ones_are_not_missed(tmp_path):
    folder, follower = _follower(tmp_path)
    _write(folder, "f2", "2")
    follower.look()
    (folder / "f2.txt").unlink()  # a camera clearing what was processed
    _write(folder, "f3", "3")
    assert _kinds(follower.look()) == [("done", "f3")]
    _write(folder, "f1", "1")
    with pytest.raises(InputError, match="frame 'f1' appeared before frames already processed"):
        follower.look()


def test_a_resumed_run_takes_the_frames_done_from_the_cache(tmp_path):
    folder, follower = _follower(tmp_path)
    for name in ("f1", "f2"):
        _write(folder, name, "1")
    follower.look()
    _, again = _follower(tmp_path)
    _write(folder, "f3", "1")
    assert _kinds(again.look()) == [("cached", "f2"), ("done", "f3")]
    assert again._last.output("total").values.tolist() == [3.0, 3.0]


def test_only_the_last_frames_run_is_held(tmp_path):
    folder, follower = _follower(tmp_path)
    for name in ("f1", "f2", "f3"):
        _write(folder, name, "1")
    follower.look()
    assert follower._last.execution.previous is None  # the frame before was let go once this one was done
    assert [r["name"] for r in follower.records] == ["f1", "f2", "f3"]


def test_a_quiet_run_says_where_it_stands(tmp_path):
    folder, follower = _follower(tmp_path, quiet_s=0.0)
    events = follower.look()
    assert _kinds(events) == [("idle", "")] and "0 frames listed after the start" in events[0].text


def test_mistakes_of_the_whole_run_end_it_before_any_frame(tmp_path):
    (tmp_path / "live.yaml").write_text(GRAPH)
    graph = load_graph(tmp_path / "live.yaml")
    (tmp_path / "camera").mkdir()
    with pytest.raises(InputError, match="inside the cache"):
        Follower(graph, str(tmp_path / "camera"), tmp_path / "cache", tmp_path / "cache" / "out")
    with pytest.raises(GraphError, match="unknown target"):
        Follower(graph, str(tmp_path / "camera"), tmp_path / "cache", tmp_path / "out", targets=["totl"])
    with pytest.raises(InputError, match="the folder the frames are written to"):
        Follower(graph, str(tmp_path / "nowhere"), tmp_path / "cache", tmp_path / "out")


def test_frames_already_done_are_listed_not_built_on_each_look(tmp_path):
    from dagpipe.model.dataset import expand_frames

    folder, follower = _follower(tmp_path)
    for i in range(1, 6):
        _write(folder, f"f{i}", str(i))
    assert [e.frame for e in follower.look()] == ["f1", "f2", "f3", "f4", "f5"]
    frames = expand_frames(follower.graph, allow_empty=True, listed_only=follower._done)
    # the done frames come back by name with the dataset's own graph; none was built for its frame
    assert [f.name for f in frames] == ["f1", "f2", "f3", "f4", "f5"]
    assert all(f.graph is follower.graph for f in frames)
    _write(folder, "f6", "6")
    assert _kinds(follower.look()) == [("done", "f6")]
    assert follower._last.output("total").values.tolist() == [21.0, 6.0]
    built = expand_frames(follower.graph, allow_empty=True, listed_only={"f1"})
    assert built[0].graph is follower.graph and built[1].graph is not follower.graph and built[1].graph.name.endswith(".f2")


def test_an_idle_look_lists_the_folder_again_only_when_it_changed(tmp_path):
    folder, follower = _follower(tmp_path)
    follower._listing.racy_s = 0.0  # this filesystem's clock has nanoseconds: no tick to wait out
    for i in range(200):
        (folder / f"other{i}.dat").write_text("")
    _write(folder, "f1", "1", age_s=5)
    assert _kinds(follower.look()) == [("done", "f1")]
    listed = follower._listing.listed_ns
    assert follower.look() == [] and follower._listing.listed_ns == listed  # nothing changed: not listed again
    _write(folder, "f2", "2")
    assert _kinds(follower.look()) == [("done", "f2")] and follower._listing.listed_ns > listed
    # a file deeper down (a pattern like left/{frame}.png) changes the listing as well
    (folder / "left").mkdir()
    follower.look()
    frames, state = follower._listing.lookup(follower.graph)
    assert frames is not None
    (folder / "left" / "f3.png").write_bytes(b"")
    assert follower._listing.lookup(follower.graph)[0] is None


def test_a_listing_younger_than_the_clock_tick_is_not_reused(tmp_path):
    folder, follower = _follower(tmp_path)
    _write(folder, "f1", "1")
    assert _kinds(follower.look()) == [("done", "f1")]
    # the folder changed just now: a file written within the same tick would leave its time as it is
    assert follower._listing.lookup(follower.graph)[0] is None


def test_the_cache_is_written_behind_each_frame_and_every_frame_says_how_long_after_its_files(tmp_path):
    folder, follower = _follower(tmp_path)
    assert isinstance(follower.cache.store, WriteBehindStore)
    _write(folder, "f1", "1 2", age_s=5.0)
    _write(folder, "f2", "10")
    assert _kinds(follower.look()) == [("done", "f1"), ("done", "f2")]
    follower.close()  # what a stop runs: every entry stored, the summary written
    frames = json.loads((tmp_path / "out" / "dataset.json").read_text())["frames"]
    since = [f["since_files_s"] for f in frames]
    assert since[0] >= 5.0 and 0 <= since[1] < 5.0  # from the files' last change, not from the look that saw them
    stored = LocalZarrStore(tmp_path / "cache").entries()
    assert {e.provenance["node"] for e in stored} == {"source", "total"}
    again = Follower(load_graph(tmp_path / "live.yaml"), str(folder), tmp_path / "cache", tmp_path / "out2", settle_s=0.0)
    assert _kinds(again.look()) == [("cached", "f2")]


@pytest.mark.parametrize(
    ("option", "message"), [("--settle=-1", "--settle -1: give a finite number"), ("--poll=0", "--poll 0: give a finite number")]
)
def test_the_live_clocks_refuse_what_is_not_a_time(tmp_path, capsys, option, message):
    from dagpipe.cli import main

    (tmp_path / "live.yaml").write_text(GRAPH)
    (tmp_path / "camera").mkdir()
    code = main(["run", str(tmp_path / "live.yaml"), "--follow", str(tmp_path / "camera"), option, "--cache", str(tmp_path / "c")])
    assert code == 2 and message in capsys.readouterr().err


def test_files_from_a_clock_ahead_of_this_one_leave_since_files_s_out_and_say_so(tmp_path, caplog):
    folder, follower = _follower(tmp_path)
    _write(folder, "f1", "1 2", age_s=-3600.0)  # modified an hour from now, by this machine's clock
    assert _kinds(follower.look()) == [("done", "f1")]
    assert follower.records[-1]["since_files_s"] is None
    assert "ahead of this machine's clock" in caplog.text and "since_files_s is left out" in caplog.text
