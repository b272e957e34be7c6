"""The one scheduling loop, driven through its Executor protocol by an executor written here."""

from __future__ import annotations

from typing import Any, Callable, Collection, Hashable, Mapping

import numpy as np

import dagpipe
from dagpipe.dataset import Frame
from dagpipe.executors import run_task
from dagpipe.scheduler import Executor, FrameRun, InlineExecutor, Scheduler, Task, TaskResult
from dagpipe.cache import open_cache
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
    return [FrameRun(Frame(name, graph), store, None) for name in names]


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
    frame = FrameRun(Frame("", graph), store, None)
    Scheduler(store, InlineExecutor(store), on_node=lambda f, r: seen.append((r.id, r.status))).run([frame])
    order = ["make", "left", "right", "both", "summary"]
    assert seen == [(n, s) for n in order for s in ("running", "ran")]
    assert list(frame.outcome.result.status) == order
