"""The one scheduling loop, driven through its Executor protocol by an executor written here."""

from __future__ import annotations

from typing import Any, Callable, Collection, Hashable, Mapping

import numpy as np

import dagpipe
from dagpipe.cache import open_cache
from dagpipe.execution.executors import run_task
from dagpipe.execution.scheduler import Executor, FrameProgress, InlineExecutor, Scheduler, Task, TaskResult
from dagpipe.model.dataset import Frame
from tests.conftest import write

# two branches off one source, so two tasks are ready at once
FORK = """
name: fork
nodes:
  make: {stage: toy_make, config: {n: 16}}
  left: {stage: toy_scale, inputs: {numbers: make}, config: {factor: 2}}
  right: {stage: toy_clip, inputs: {numbers: make}, config: {limit: 1}}
  both: {stage: toy_add, inputs: {a: left, b: right}}
  summary: {stage: toy_summary, inputs: {numbers: both}}
"""


class ReversedExecutor(Executor):
    """Holds every submitted task and, on wait, computes the newest first (as a worker on the cache
    would), and dies once on the task named in ``dies_on``: the loop must not depend on order."""

    def __init__(self, cache, dies_on: str | None = None) -> None:
        self.cache, self.dies_on = cache, dies_on
        self.held: dict[int, Task] = {}
        self.submitted: list[str] = []

    def submit(self, task: Task, inputs: Callable[[], Mapping[str, Any]]) -> Hashable:
        self.submitted.append(task.node.id)
        self.held[len(self.submitted)] = task
        return len(self.submitted)

    def wait(self, handles: Collection[Hashable]) -> list[tuple[Hashable, TaskResult | None]]:
        handle = max(h for h in handles if h in self.held)
        task = self.held.pop(handle)
        if task.node.id == self.dies_on:
            self.dies_on = None
            return [(handle, None)]
        return [(handle, run_task(self.cache, task))]


def _frames(graph, store, names=("a", "b")):
    return [FrameProgress(Frame(name, graph), store, None) for name in names]


def test_another_executor_gives_the_inline_results(tmp_path):
    graph = dagpipe.load_graph(write(tmp_path / "fork.yaml", FORK))
    inline = dagpipe.run(graph, cache=tmp_path / "inline")
    store = open_cache(tmp_path / "cache")
    executor = ReversedExecutor(store, dies_on="left")
    frames = _frames(graph, store)
    Scheduler(store, executor, retries=1).run(frames)
    # one task per distinct key over both frames; the death of 'left' retried it once
    assert sorted(executor.submitted) == ["both", "left", "left", "make", "right", "summary"]
    for frame in frames:
        result = frame.outcome.result
        assert frame.outcome.ok and result.metrics == inline.metrics
        np.testing.assert_array_equal(np.asarray(result.output("both")), np.asarray(inline.output("both")))
    assert set(frames[0].outcome.result.status.values()) == {"ran"}
    assert set(frames[1].outcome.result.status.values()) == {"cached"}  # computed once, for the first frame


def test_a_task_that_always_kills_its_worker_fails_its_frames_only(tmp_path):
    graph = dagpipe.load_graph(write(tmp_path / "fork.yaml", FORK))
    store = open_cache(tmp_path / "cache")

    class Dying(ReversedExecutor):
        def wait(self, handles):
            handle = max(h for h in handles if h in self.held)
            task = self.held.pop(handle)
            return [(handle, None if task.node.id == "right" else run_task(self.cache, task))]

    frames = _frames(graph, store, names=("a",))
    Scheduler(store, Dying(store), retries=2).run(frames)
    outcome = frames[0].outcome
    assert not outcome.ok and outcome.node == "right" and "died 3 times" in outcome.error
    assert outcome.status["make"] == "ran"


def test_inline_runs_the_nodes_in_order(tmp_path):
    graph = dagpipe.load_graph(write(tmp_path / "fork.yaml", FORK))
    store = open_cache(tmp_path / "cache")
    seen: list[tuple[str, str]] = []
    frame = FrameProgress(Frame("", graph), store, None)
    Scheduler(store, InlineExecutor(store), on_node=lambda f, r: seen.append((r.id, r.status))).run([frame])
    order = ["make", "left", "right", "both", "summary"]
    assert seen == [(n, s) for n in order for s in ("running", "ran")]
    assert list(frame.outcome.result.status) == order


# --- what the review of the one loop found: frames fail alone, and an interrupt keeps the others' records

from dagpipe import Config, stage  # noqa: E402
from tests.toy_stages import Numbers  # noqa: E402


class InterruptConfig(Config):
    at_size: int = 0  # 0: never


@stage("toy_interrupt", outputs={"numbers": Numbers})
def toy_interrupt(config: InterruptConfig, numbers: Numbers) -> Numbers:
    """Raise KeyboardInterrupt (a user's Ctrl-C) for inputs of one size."""
    if numbers.values.size == config.at_size:
        raise KeyboardInterrupt
    return numbers


DATASET = """
name: ds
nodes:
  make: {stage: toy_make, config: {sizes: [8, 16, 24]}}
  intr: {stage: toy_interrupt, inputs: {numbers: make}}
  summary: {stage: toy_summary, inputs: {numbers: intr}}
"""


def _dataset(tmp_path, **overrides):
    from dagpipe.model.dataset import expand_frames

    return expand_frames(dagpipe.load_graph(write(tmp_path / "ds.yaml", DATASET), overrides))


def test_an_interrupt_keeps_the_records_of_frames_it_never_reached(tmp_path):
    import pytest

    from dagpipe.execution.executors import run_frames

    cache = open_cache(tmp_path / "cache")
    run_frames(_dataset(tmp_path), cache)
    before = cache.history.last_statuses("ds.n24")
    with pytest.raises(KeyboardInterrupt):
        run_frames(_dataset(tmp_path, **{"intr.at_size": 16, "make.seed": 1}), cache)
    assert cache.history.last_statuses("ds.n24") == before  # never started: as it was
    interrupted = cache.history.last_statuses("ds.n16")
    assert interrupted == {"make": "ran"}  # the node that was running is not recorded as if it had run
    again = dagpipe.plan(_dataset(tmp_path, **{"make.seed": 1})[1].graph, cache=cache)
    assert {r.id: r.reason for r in again}["intr"] != "its output is no longer in the cache"


def test_a_frame_that_cannot_be_read_or_exported_fails_alone(tmp_path):
    import shutil

    from dagpipe.execution.executors import run_frames

    cache = open_cache(tmp_path / "cache")
    first = run_frames(_dataset(tmp_path), cache, out_dir=tmp_path / "out")
    made = next(e for e in cache.store.entries() if e.provenance.get("node") == "make" and e.provenance["config"]["n"] == 8)
    (made.path / "zarr.json").unlink()  # a corrupt entry, whose removal then fails: tmp/ is a file
    shutil.rmtree(tmp_path / "cache" / "tmp", ignore_errors=True)
    (tmp_path / "cache" / "tmp").write_text("")
    (tmp_path / "out" / "n16" / "run.json").unlink()
    (tmp_path / "out" / "n16" / "run.json").mkdir()  # frame n16's outputs cannot be written
    result = run_frames(_dataset(tmp_path), cache, out_dir=tmp_path / "out")
    outcomes = {f.name: f for f in result.frames}
    assert not outcomes["n8"].ok and "tmp" in outcomes["n8"].error
    assert not outcomes["n16"].ok and outcomes["n16"].status == {"make": "cached", "intr": "cached", "summary": "cached"}
    assert outcomes["n24"].ok and all(f.ok for f in first.frames)


def test_every_frames_out_dir_is_checked_before_anything_runs(tmp_path):
    import pytest

    from dagpipe.errors import InputError
    from dagpipe.execution.executors import run_frames

    cache = open_cache(tmp_path / "cache")
    (tmp_path / "cache").mkdir()
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "n8").symlink_to(tmp_path / "cache")
    with pytest.raises(InputError, match="inside the cache"):
        run_frames(_dataset(tmp_path), cache, out_dir=tmp_path / "out")
    assert not list(cache.store.entries())


def test_a_failed_frame_lets_go_of_its_values(tmp_path):
    cache = open_cache(tmp_path / "cache")
    graph = dagpipe.load_graph(write(tmp_path / "chain.yaml", CHAIN_FAILING))
    frames = [FrameProgress(Frame(name, graph), cache, None) for name in ("a", "b")]
    Scheduler(cache, InlineExecutor(cache)).run(frames)
    assert all(not f.outcome.ok for f in frames) and all(not f.execution.values for f in frames)


CHAIN_FAILING = """
name: failing
nodes:
  make: {stage: toy_make, config: {n: 100000}}
  fail: {stage: toy_fail, inputs: {numbers: make}}
"""


# --- a dataset on workers: the earliest frame's next task goes first, and every frame's latency is kept


class OneWorker(ReversedExecutor):
    """One task at a time (``capacity`` 1), computed on ``wait``, in the order it was submitted."""

    capacity = 1

    def wait(self, handles):
        handle = min(h for h in handles if h in self.held)
        task = self.held.pop(handle)
        self.done.append(task.order)
        return [(handle, run_task(self.cache, task))]


def test_a_worker_that_frees_up_takes_the_earliest_frames_next_task(tmp_path):
    store = open_cache(tmp_path / "cache")
    frames = [FrameProgress(f, store, None) for f in _dataset(tmp_path)]
    executor = OneWorker(store)
    executor.done = []
    Scheduler(store, executor).run(frames)
    # frame by frame, as the inline executor goes: not every frame's source before any frame's second node
    assert executor.done == [0, 0, 0, 1, 1, 1, 2, 2, 2]
    finished = [f.outcome.finished_s for f in frames]
    assert finished == sorted(finished) and all(f.outcome.ok for f in frames)
    assert all(0 < f.outcome.latency_s <= f.outcome.finished_s for f in frames)


def test_without_a_capacity_every_ready_task_is_handed_over_with_its_frames_order(tmp_path):
    store = open_cache(tmp_path / "cache")
    frames = [FrameProgress(f, store, None) for f in _dataset(tmp_path)]
    executor = ReversedExecutor(store)
    orders: list[int] = []
    submit = executor.submit
    executor.submit = lambda task, inputs: (orders.append(task.order), submit(task, inputs))[1]
    Scheduler(store, executor).run(frames)
    assert orders[:3] == [0, 1, 2]  # every frame's source at once: an executor without a capacity orders them itself
    assert all(f.outcome.ok for f in frames)
