"""One scheduling loop for every run, and the executors it hands cache misses to.

A run is one or more frames (:class:`dagpipe.model.dataset.Frame`: a name
and a graph; a dataset's frames, an ablation's variants, or one graph), each
followed through the loop by its :class:`FrameProgress`. The loop keys every
frame's ready nodes in topological order (:meth:`Scheduler.key_ready_nodes`):
a node whose inputs are known gets its cache key; a hit concludes it at once
(:meth:`~Scheduler.conclude_node`), a miss becomes a :class:`Task` named by
its key (one task per distinct key, however many frames need it), queued and
handed to an :class:`Executor` (:meth:`~Scheduler.submit_queued`), which
computes it into the cache. As tasks finish (:meth:`~Scheduler.take_results`,
:meth:`~Scheduler.finished`), the nodes waiting on them learn their outputs'
digests and their consumers can be keyed; a frame whose nodes are all
concluded is finished (its records committed, its outputs exported).

:class:`InlineExecutor` computes each task in this process as soon as it
is submitted, on the input values the run holds in memory, so a run on it
goes through the nodes in order, one at a time: that is
:func:`dagpipe.run`. The process-pool and Dask executors
(:mod:`dagpipe.execution.executors`) run tasks on workers that read their inputs
from the cache and return only keys.

A worker that dies fails every task in flight in its pool, not only its
own: those become suspects and run again one at a time, and only a task
that dies alone counts against its ``retries``.
"""

from __future__ import annotations

import dataclasses
import heapq
import itertools
import logging
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Collection, Hashable, Iterable, Mapping

from dagpipe.cache import Cache
from dagpipe.cache.store import EntryInfo
from dagpipe.errors import CorruptEntry, DagpipeError, InputError
from dagpipe.execution.compute import Execution, NodeReport, RunResult, compute_entry, finish, prepare
from dagpipe.fileio import safe_component
from dagpipe.model.dataset import Frame
from dagpipe.model.graph import Node
from dagpipe.model.keys import KeyParts

__all__ = ["Task", "TaskResult", "Executor", "InlineExecutor", "FrameProgress", "FrameOutcome", "Scheduler"]

log = logging.getLogger("dagpipe")


@dataclass(frozen=True)
class Task:
    """What a worker needs to compute one cache entry (small: no arrays)."""

    key: str
    node: Node
    parts: KeyParts
    graph_name: str
    graph_file: str | None
    inputs: Mapping[str, tuple[str, str]]  # port -> (entry key, output name)
    order: int = 0  # the position of the first frame that waits on it: of the tasks ready, the lowest goes first


@dataclass
class TaskResult:
    """What became of a task: its entry is in the cache (``error`` None; ``ran`` whether this task
    computed it, in ``seconds`` of the stage and ``timings`` of its parts, on ``host``/``pid``), or
    computing it failed (``error``, the text any executor can carry, and ``exit_code``). A task computed
    in this process (:class:`InlineExecutor`) also holds the entry (``info``), the values (``outputs``)
    and the error itself (``exception``); from a worker they travel as text, the values through the cache."""

    key: str
    ran: bool = False
    seconds: float = 0.0
    timings: dict[str, float] | None = None
    host: str | None = None
    pid: int | None = None
    error: str | None = None
    exit_code: int = 0
    info: EntryInfo | None = None
    outputs: dict[str, Any] | None = None
    exception: DagpipeError | None = None
    planned: bool = False  # a plan's: the entry would be computed, its outputs (so its consumers' keys) unknown

    @classmethod
    def failed(cls, key: str, error: str | DagpipeError, exit_code: int = 1) -> "TaskResult":
        if isinstance(error, DagpipeError):
            return cls(key, error=str(error), exit_code=error.exit_code, exception=error)
        return cls(key, error=error, exit_code=exit_code)


class Executor(ABC):
    """Where cache misses are computed.

    ``submit`` starts a task and returns a handle; ``wait`` blocks until at
    least one of ``handles`` is done and returns ``(handle, result)`` pairs,
    the result None when the worker died (the task is retried); ``close``
    releases the workers. ``inputs`` gives the task's input values in this
    process, for an executor that computes here; workers elsewhere read
    them from the cache.
    """

    synchronous = False  # True: a task is done when submit returns
    computes = True  # False: a plan's, whose tasks only say they would run
    # How many tasks it runs at once (None: it takes all and orders them itself, by Task.order). The loop
    # holds the others back, so that a worker that frees up takes the earliest frame's next task, not the
    # next frame's source: a frame's outputs come out one frame's time after it started, not at the end.
    capacity: int | None = None

    @property
    def dashboard(self) -> str | None:
        """Where to watch the workers (Dask's dashboard), if anywhere."""
        return None

    @abstractmethod
    def submit(self, task: Task, inputs: Callable[[], Mapping[str, Any]]) -> Hashable: ...

    @abstractmethod
    def wait(self, handles: Collection[Hashable]) -> list[tuple[Hashable, TaskResult | None]]: ...

    def close(self) -> None:
        return None


class InlineExecutor(Executor):
    """Computes each task in this process as it is submitted."""

    synchronous = True

    def __init__(self, cache: Cache) -> None:
        self.cache = cache
        self._done: dict[int, TaskResult] = {}
        self._count = 0

    def submit(self, task: Task, inputs: Callable[[], Mapping[str, Any]]) -> Hashable:
        self._count += 1
        try:
            info, outputs, timings = compute_entry(
                self.cache.store, task.node, task.parts, inputs(), graph_name=task.graph_name, graph_file=task.graph_file
            )
        except DagpipeError as exc:
            self._done[self._count] = TaskResult.failed(task.key, exc)
        else:
            self._done[self._count] = TaskResult(
                task.key, ran=True, seconds=timings["compute"], timings=timings, info=info, outputs=outputs
            )
        return self._count

    def wait(self, handles: Collection[Hashable]) -> list[tuple[Hashable, TaskResult | None]]:
        return [(h, self._done.pop(h)) for h in list(handles) if h in self._done]


class PlanExecutor(Executor):
    """Computes nothing: every task is a node that would run (:func:`dagpipe.plan`). The loop then
    changes nothing either: no entry is discarded, no record kept, no output exported."""

    synchronous = True
    computes = False

    def __init__(self) -> None:
        self._done: dict[int, TaskResult] = {}
        self._count = 0

    def submit(self, task: Task, inputs: Callable[[], Mapping[str, Any]]) -> Hashable:
        self._count += 1
        self._done[self._count] = TaskResult(task.key, planned=True)
        return self._count

    def wait(self, handles: Collection[Hashable]) -> list[tuple[Hashable, TaskResult | None]]:
        return [(h, self._done.pop(h)) for h in list(handles) if h in self._done]


@dataclass
class FrameOutcome:
    name: str
    result: RunResult | None = None
    error: str | None = None
    exit_code: int = 0
    node: str | None = None
    status: dict[str, str] | None = None  # a failed frame's node statuses up to the failure
    exception: DagpipeError | None = None  # what failed it, when it failed in this process (a worker's says only its text)
    latency_s: float | None = None  # from the run's first work on it (a task submitted, an entry found) to its end
    finished_s: float | None = None  # from the start of the run to its end

    @property
    def ok(self) -> bool:
        return self.error is None

    def failure(self) -> DagpipeError:
        """A failed frame's error, to raise: the one it raised in this process, or one of a worker's text and exit code."""
        if self.exception is not None:
            return self.exception
        error = DagpipeError(self.error)
        error.exit_code = self.exit_code
        return error

    def as_json(self) -> dict[str, Any]:
        status = self.result.status if self.result is not None else self.status or {}
        ran = sum(1 for s in status.values() if s == "ran")
        return {
            "name": self.name,
            "status": "ok" if self.ok else "failed",
            "error": self.error,
            "node": self.node,
            "ran": ran,
            "cached": len(status) - ran,
            "metrics": self.result.metrics if self.result is not None else None,
            "latency_s": None if self.latency_s is None else round(self.latency_s, 3),
            "finished_s": None if self.finished_s is None else round(self.finished_s, 3),
        }


class FrameProgress:
    """One frame's part of a run: its nodes still to key, how many wait on tasks, its outcome."""

    def __init__(self, frame: Frame, cache: Cache, targets: Iterable[str] | None, run_id: str | None = None) -> None:
        self.frame = frame
        self.run_id = run_id  # the record of the run it is part of (its run.json names it)
        self.order = prepare(frame.graph, targets)  # its files are checked here, before anything runs
        self.index = {node_id: i for i, node_id in enumerate(self.order, start=1)}
        self.exports = list(targets) if targets else [n for n in frame.graph.outputs if n in self.order]
        self.execution = Execution(frame.graph, cache, self.order, keep=set(self.exports))
        self.pending = list(self.order)
        self.waiting = 0
        self.settled = 0  # nodes with a final status
        self.started: dict[str, float] = {}
        self.position = 0  # its place in the run: the scheduler serves earlier frames first
        self.began: float | None = None  # when the run first worked on it
        self.outcome: FrameOutcome | None = None
        self.exception: DagpipeError | None = None  # what stopped it, for a caller that raises it
        self.before: FrameProgress | None = None  # the previous frame, where a node takes its outputs ('previous')
        self.after: FrameProgress | None = None
        self.unknown: set[str] = set()  # a plan's nodes that would run, and those whose keys wait on them


def frame_dir(out: Path | None, frame: Frame) -> Path | None:
    """A frame's outputs go to ``out/<frame>``; a graph run as its own single frame (name "") to ``out``."""
    if out is None:
        return None
    return out / safe_component(frame.name) if frame.name else out


class Scheduler:
    """The loop: key → lookup → ready queue → submit → store → the consumers' keys.

    ``on_node(frame, report)`` is called when a node starts running and when
    it is done; ``on_frame(frame)`` when a frame is finished or failed.
    """

    def __init__(
        self,
        cache: Cache,
        executor: Executor,
        *,
        on_node: Callable[[FrameProgress, NodeReport], None] | None = None,
        on_frame: Callable[[FrameProgress], None] | None = None,
        retries: int = 2,
        out: Path | None = None,
    ) -> None:
        self.cache, self.executor, self.retries, self.out = cache, executor, retries, out
        self.on_node = on_node or (lambda frame, report: None)
        self.on_frame = on_frame or (lambda frame: None)
        self.waiters: dict[str, list[tuple[FrameProgress, str]]] = {}  # task key -> the nodes waiting on it
        self.tasks: dict[str, tuple[Task, Callable[[], Mapping[str, Any]]]] = {}
        # tasks to submit, a heap of (order, arrival, key): the earliest frame's first, then first come; an
        # entry whose order is no longer the key's (an earlier frame came to share the task) is stale
        self.queue: list[tuple[int, int, str]] = []
        self.queued: dict[str, int] = {}  # the order of each task still to submit
        self.arrivals = itertools.count()
        self.in_flight: dict[Hashable, str] = {}
        self.attempts: dict[str, int] = {}
        self.suspects: set[str] = set()  # tasks in flight when a worker died
        self.alone: set[str] = set()  # suspects running alone (their death is their own)
        self.to_key: dict[FrameProgress, None] = {}
        self.start = time.perf_counter()

    def run(self, frames: list[FrameProgress], after: Execution | None = None) -> None:
        """Run ``frames`` in order; ``after`` is the finished run of the frame before the first (none: it is the first)."""
        if frames and frames[0].frame.graph.takes_previous:
            frames[0].execution.previous = after
            for before, later in zip(frames, frames[1:]):
                later.before, before.after = before, later
                later.execution.previous = before.execution
        self.start = time.perf_counter()
        for position, frame in enumerate(frames):
            frame.position = position
        try:
            for frame in frames:
                self.key_ready_nodes(frame)
            while True:
                while self.to_key:
                    self.key_ready_nodes(next(iter(self.to_key)))
                self.submit_queued()
                if not self.in_flight:
                    break
                self.take_results()
        except BaseException:
            for frame in frames:
                if frame.outcome is None and frame.execution.reports:
                    frame.execution.commit()  # an interrupted run keeps what its started frames computed
            raise

    def key_ready_nodes(self, frame: FrameProgress) -> None:
        """Key every node of ``frame`` whose inputs are known, in order; queue the misses."""
        self.to_key.pop(frame, None)
        execution, graph = frame.execution, frame.frame.graph
        progressed = True
        while progressed and frame.outcome is None:
            progressed = False
            for node_id in list(frame.pending):
                if frame.outcome is not None:
                    return
                node = graph.nodes[node_id]
                if self._waits_on_unknown(frame, node):
                    progressed = True
                    continue
                if any(ref.node not in execution.infos for ref in node.inputs.values()):
                    continue
                if not execution.previous_ready(node):
                    before = frame.before
                    if before is None:  # the run it continues (run_frames(after=...)) does not hold that output
                        missing = next(str(r) for r in node.previous.values())
                        self.fail(
                            frame,
                            node_id,
                            f"node '{node_id}' takes '{missing}' of the frame before, which the run it continues does not hold",
                            1,
                        )
                        return
                    if before.outcome is not None:  # it ended without the output this node takes
                        ref = next(r for r in node.previous.values() if r.node not in before.execution.infos)
                        self.fail(
                            frame, node_id, f"node '{node_id}' takes '{ref}' of the previous frame '{before.frame.name}', which failed", 1
                        )
                        return
                    continue
                frame.pending.remove(node_id)
                progressed = True
                start = time.perf_counter()
                try:
                    parts = execution.key_for(node)
                    info, report = execution.look_up(node, parts, discard_corrupt=self.executor.computes)
                except DagpipeError as exc:  # a file that cannot be hashed, a cache that cannot be read
                    self.fail(frame, node_id, exc)
                    return
                report.add("key", time.perf_counter() - start)
                if info is not None:
                    report.seconds = time.perf_counter() - start
                    self.conclude_node(frame, node, report)
                    continue
                frame.started[node_id] = start
                self.on_node(frame, report)
                frame.waiting += 1
                if parts.key not in self.waiters:
                    inputs = {port: (execution.infos[ref.node].key, ref.output or "") for port, ref in node.inputs.items()}
                    if execution.previous is not None:
                        inputs.update(
                            {port: (execution.previous.infos[ref.node].key, ref.output or "") for port, ref in node.previous.items()}
                        )
                    task = Task(parts.key, node, parts, graph.name, graph.file, inputs, order=frame.position)
                    self.tasks[parts.key] = (task, execution.inputs_of(node))
                    self._enqueue(parts.key, frame.position)
                elif frame.position < self.queued.get(parts.key, -1):  # an earlier frame shares a task still to submit
                    task, inputs_of = self.tasks[parts.key]
                    self.tasks[parts.key] = (dataclasses.replace(task, order=frame.position), inputs_of)
                    self._enqueue(parts.key, frame.position)
                elif parts.key not in self.queued:  # it shares a task already running: its clock starts now
                    frame.began = frame.began or time.perf_counter()
                self.waiters.setdefault(parts.key, []).append((frame, node_id))
                if self.executor.synchronous:  # done now: the next node in order may need it
                    self.submit_queued()
                    self.take_results()
        if frame.outcome is None and not frame.pending and frame.waiting == 0:
            self.finish(frame)

    def _waits_on_unknown(self, frame: FrameProgress, node: Node) -> bool:
        """A plan's node whose key cannot be known (an input, or one of the frame before, would run):
        concluded as ``would run?``, naming that input."""
        unknown = [ref.node for ref in node.inputs.values() if ref.node in frame.unknown]
        before = frame.before.unknown if frame.before is not None else set()
        earlier = [ref.node for ref in node.previous.values() if ref.node in before]
        if not (unknown or earlier):
            return False
        frame.pending.remove(node.id)
        frame.unknown.add(node.id)
        reason = (
            f"depends on '{unknown[0]}', which would run"
            if unknown
            else f"depends on '{earlier[0]}' of the previous frame, which would run"
        )
        report = NodeReport(node.id, node.stage.name, "would run?", reason=reason)
        frame.execution.reports[node.id] = report
        self.conclude_node(frame, node, report)
        return True

    def take_results(self) -> None:
        """Take the results of the tasks that are done (waiting until one is)."""
        for handle, result in self.executor.wait(set(self.in_flight)):
            self.finished(self.in_flight.pop(handle), result)

    def submit_queued(self) -> None:
        """Submit queued tasks, the earliest frame's first, as many as the executor runs at once; while a
        worker death is unexplained, one suspect at a time."""
        while self.queued and self._has_room():
            if self.suspects:
                if self.in_flight:
                    return
                entry = min(e for e in self.queue if e[2] in self.suspects and self.queued.get(e[2]) == e[0])
                self.queue.remove(entry)
                heapq.heapify(self.queue)
                key = entry[2]
                self.alone.add(key)
            else:
                order, _, key = heapq.heappop(self.queue)
                if self.queued.get(key) != order:
                    continue
            del self.queued[key]
            task, inputs = self.tasks[key]
            now = time.perf_counter()
            for frame, _ in self.waiters[key]:
                frame.began = frame.began or now
            self.in_flight[self.executor.submit(task, inputs)] = key
            if self.suspects:
                return

    def _has_room(self) -> bool:
        capacity = self.executor.capacity  # read each time: a cluster knows its workers once it is up
        return capacity is None or len(self.in_flight) < capacity

    def _enqueue(self, key: str, order: int) -> None:
        self.queued[key] = order
        heapq.heappush(self.queue, (order, next(self.arrivals), key))

    def finished(self, key: str, result: TaskResult | None) -> None:
        """A task is done (``result``), or its worker died (None: retried while it may be)."""
        if result is None:
            if key in self.alone:
                self.attempts[key] = self.attempts.get(key, 0) + 1
            if self.attempts.get(key, 0) <= self.retries:
                log.warning("a worker died while computing %s; retrying (%d/%d)", key, self.attempts.get(key, 0), self.retries)
                self.suspects.add(key)
                self.alone.discard(key)
                self._enqueue(key, -1)  # before any other
                return
            result = TaskResult.failed(key, f"the worker died {self.attempts[key]} times computing this node")
        self.suspects.discard(key)
        self.alone.discard(key)
        self.tasks.pop(key, None)
        first = True
        for frame, node_id in self.waiters.pop(key, []):
            frame.waiting -= 1
            if frame.outcome is not None:
                continue
            if result.error is not None:
                self.fail(frame, node_id, result.exception or result.error, result.exit_code)
                continue
            if result.planned:  # it would run: its consumers cannot be keyed
                report = frame.execution.reports[node_id]
                report.status = "would run"
                frame.unknown.add(node_id)
                self.conclude_node(frame, frame.frame.graph.nodes[node_id], report)
                self.to_key[frame] = None
                continue
            info = result.info or self._written(key)
            if info is None:
                self.fail(frame, node_id, f"the worker reported node '{node_id}' done but its entry {key} is not in the cache", 1)
                continue
            node = frame.frame.graph.nodes[node_id]
            # a computation several frames share ran once: the others read it
            ran = result.ran and first
            here = result.outputs is not None  # computed in this process: its time is the whole node's
            seconds = (time.perf_counter() - frame.started.pop(node_id)) if here else result.seconds if ran else 0.0
            frame.execution.completed(
                node,
                info,
                ran=ran,
                timings=result.timings,
                outputs=result.outputs if first else None,
                seconds=seconds,
            )
            first = False
            self.conclude_node(frame, node, frame.execution.reports[node_id])
            self.to_key[frame] = None

    def _written(self, key: str) -> EntryInfo | None:
        try:
            return self.cache.store.lookup(key)
        except CorruptEntry as exc:
            log.warning("entry %s written by a worker is corrupt: %s", key, exc.reason)
            return None

    def conclude_node(self, frame: FrameProgress, node: Node, report: NodeReport) -> None:
        frame.began = frame.began or time.perf_counter()
        frame.execution.release_inputs(node)
        frame.settled += 1
        self.on_node(frame, report)
        if frame.after is not None:  # a node of the next frame may wait on this one
            self.to_key[frame.after] = None

    def fail(self, frame: FrameProgress, node_id: str, error: DagpipeError | str, exit_code: int | None = None) -> None:
        if frame.outcome is not None:
            return
        execution = frame.execution
        status: dict[str, str] = {n: r.status for n, r in execution.reports.items() if r.status in ("ran", "cached")}
        code = error.exit_code if isinstance(error, DagpipeError) else exit_code or 1
        name = frame.frame.name
        frame.exception = error if isinstance(error, DagpipeError) else None
        frame.outcome = FrameOutcome(
            name, error=f"frame '{name}': {error}", exit_code=code, node=node_id, status=status, exception=frame.exception
        )
        frame.pending.clear()
        if frame.after is not None:
            self.to_key[frame.after] = None
        execution.values.clear()  # a failed frame's values serve nothing: the other frames go on without them
        try:
            if not self.executor.computes:
                pass  # a plan keeps nothing
            elif isinstance(error, InputError):
                execution.roll_back()  # a frame stopped by bad input leaves the cache as it was
            else:
                execution.commit()  # keep the records of what this frame did compute
        except DagpipeError as exc:  # the failure reported is the frame's own, not this one
            log.warning("frame '%s': its records could not be kept: %s", name, exc)
        execution.release_previous()
        self._ended(frame)

    def finish(self, frame: FrameProgress) -> None:
        execution = frame.execution
        execution.reports = {n: execution.reports[n] for n in frame.order if n in execution.reports}
        name = frame.frame.name
        if not self.executor.computes:  # a plan: nothing to commit or export
            frame.outcome = FrameOutcome(name, status={n: r.status for n, r in execution.reports.items()})
            self._ended(frame)
            return
        try:
            result = finish(execution, frame.frame.graph, frame.exports, frame_dir(self.out, frame.frame), run_id=frame.run_id)
        except DagpipeError as exc:  # its outputs cannot be written: this frame fails, the others go on
            status: dict[str, str] = {n: r.status for n, r in execution.reports.items()}
            frame.outcome = FrameOutcome(name, error=f"frame '{name}': {exc}", exit_code=exc.exit_code, status=status, exception=exc)
            frame.exception = exc
        else:
            frame.outcome = FrameOutcome(name, result=result)
        execution.release_previous()  # exported (a corrupt entry healed on the way): the frame before is no longer needed
        self._ended(frame)

    def _ended(self, frame: FrameProgress) -> None:
        assert frame.outcome is not None
        now = time.perf_counter()
        frame.outcome.latency_s = now - (frame.began or now)
        frame.outcome.finished_s = now - self.start
        self.on_frame(frame)
