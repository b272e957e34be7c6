"""Running the frames of a dataset: in this process, in a process pool, or on Dask.

The driver walks every frame's graph in topological order. A node whose
inputs are known gets its cache key; a hit costs nothing, and only a miss
becomes a task, named by its key (one task per distinct key, however many
frames need it). A worker loads the task's inputs from the shared cache,
runs the stage, writes the entry into the cache (atomically, as every
write) and returns its key only: arrays never pass through the driver or a
scheduler. When a task finishes, the nodes waiting on it learn their
outputs' digests from the cache and their consumers can be keyed.

Faults: a worker that dies mid-task leaves at most a temporary directory
(never a readable entry) and the task is retried (``retries`` times; Dask
reschedules it itself); a stage error fails that frame only, named in the
result, and every other frame goes on. A re-run computes only what is
missing.
"""

from __future__ import annotations

import logging
import os
import platform
import sys
import time
from collections import deque
from concurrent.futures import FIRST_COMPLETED, CancelledError, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Literal, Mapping

from .dataset import Frame, aggregate_metrics
from .errors import CorruptEntry, DagpipeError, InputError
from .graph import Node
from .keys import KeyParts, stage_code
from .runner import NodeReport, RunResult, _Execution, _prepare, check_out_dir, compute_entry, finish, run
from .store import LocalZarrStore, open_store, safe_component

__all__ = ["Task", "run_task", "run_frames", "FramesResult", "FrameOutcome"]

log = logging.getLogger("dagpipe")

ExecutorName = Literal["local", "processes", "dask"]

# the thread pools of OpenMP, BLAS and numba read these when they start
_THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")


@dataclass(frozen=True)
class Task:
    """What a worker needs to compute one cache entry (small: no arrays)."""

    key: str
    node: Node
    parts: KeyParts
    graph_name: str
    graph_file: str | None
    inputs: Mapping[str, tuple[str, str]]  # port -> (entry key, output name)


_STORES: dict[str, LocalZarrStore] = {}


def run_task(root: str, task: Task) -> dict[str, Any]:
    """Compute ``task`` into the store at ``root`` unless it is there already (runs on a worker).

    Returns ``{"key", "ran", "seconds", "host", "pid"}``, or ``{"key",
    "error", "exit_code"}`` when the stage fails (errors travel as text, so
    any executor can carry them).
    """
    store = _STORES.get(root)
    if store is None:
        store = _STORES[root] = open_store(root)
    result: dict[str, Any] = {"key": task.key, "host": platform.node(), "pid": os.getpid(), "ran": False, "seconds": 0.0}
    try:
        try:
            found = store.lookup(task.key)
        except CorruptEntry:
            store.discard(task.key)
            found = None
        if found is None:
            if stage_code(task.node.stage) != task.parts.code:
                # a long-lived worker imported the stage before its code changed: its output would
                # be stored under a key that promises the new code
                raise DagpipeError(
                    f"the worker at {platform.node()} (pid {os.getpid()}) runs other code of stage "
                    f"'{task.node.stage.name}' than this run; restart the cluster's workers"
                )
            values = {}
            for port, (key, output) in task.inputs.items():
                info = store.lookup(key)
                if info is None:
                    raise DagpipeError(f"input '{port}' (cache entry {key}) is missing from the cache")
                values[port] = store.load(info, output)
            _, _, timings = compute_entry(
                store, task.node, task.parts, values, graph_name=task.graph_name, graph_file=task.graph_file
            )
            store.flush_memos()
            result.update(ran=True, seconds=timings["compute"], timings=timings)
    except CorruptEntry as exc:
        store.discard(exc.key)
        message = f"an input's cache entry {exc.key} was corrupt ({exc.reason}); it is discarded: run again to recompute it"
        return {"key": task.key, "error": message, "exit_code": 1}
    except DagpipeError as exc:
        return {"key": task.key, "error": str(exc), "exit_code": exc.exit_code}
    except Exception as exc:  # a bug, not a stage failure (compute_entry wraps those)
        return {"key": task.key, "error": f"{type(exc).__name__}: {exc}", "exit_code": 1}
    return result


@dataclass
class FrameOutcome:
    name: str
    result: RunResult | None = None
    error: str | None = None
    exit_code: int = 0
    node: str | None = None
    status: dict[str, str] | None = None  # a failed frame's node statuses up to the failure

    @property
    def ok(self) -> bool:
        return self.error is None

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
        }


@dataclass
class FramesResult:
    graph: str
    frames: list[FrameOutcome]
    executor: str
    seconds: float
    out_dir: Path | None = None
    dashboard: str | None = None

    @property
    def aggregate(self) -> dict[str, dict[str, float]]:
        return aggregate_metrics([f.result.metrics for f in self.frames if f.result is not None])

    @property
    def exit_code(self) -> int:
        return max((f.exit_code for f in self.frames), default=0)

    def _rows(self) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
        from .tables import scalars

        frames = [f.as_json() for f in self.frames]
        rows = [{"frame": f["name"] or self.graph, "status": f["status"], "ran": f["ran"], "cached": f["cached"], **scalars(f["metrics"])} for f in frames]
        return rows, [{"metric": k, **v} for k, v in self.aggregate.items()]

    def tables(self, markdown: bool = False) -> tuple[str, str]:
        """The per-frame table and the table of metrics aggregated over frames, as text (or Markdown)."""
        from .tables import columns_of, render

        rows, aggregate = self._rows()
        form = 1 if markdown else 0
        return render(rows, columns_of(rows))[form], render(aggregate, ["metric", "mean", "median", "min", "max", "frames"])[form]

    def write(self, out_dir: Path) -> None:
        """``dataset.json`` and ``frames.md`` in ``out_dir``, for a dataset (a single graph's run writes neither)."""
        import json

        from .errors import OutputError
        from .fileio import write_text

        try:
            out_dir.mkdir(parents=True, exist_ok=True)
            if len(self.frames) > 1 or self.frames[0].name:
                frames, aggregate = self.tables(markdown=True)
                write_text(out_dir / "dataset.json", json.dumps(self.as_json(), indent=1, allow_nan=True))
                write_text(out_dir / "frames.md", frames + "\n\n" + aggregate + "\n")
        except OSError as exc:
            raise OutputError(f"cannot write the dataset summary: {exc.strerror or exc}", path=str(out_dir)) from None

    def as_json(self) -> dict[str, Any]:
        return {
            "graph": self.graph,
            "executor": self.executor,
            "frames": [f.as_json() for f in self.frames],
            "aggregate": self.aggregate,
            "seconds": round(self.seconds, 3),
            "out_dir": None if self.out_dir is None else str(self.out_dir),
            "dashboard": self.dashboard,
        }


class Progress:
    """A bar over frames x stages on stderr (one line per finished frame when not a terminal)."""

    def __init__(self, frames: int, total: int, enabled: bool = True) -> None:
        self.frames, self.total, self.enabled = frames, total, enabled
        self.done = self.ran = self.finished = self.failed = 0
        self.live = enabled and sys.stderr.isatty()

    def node(self, status: str) -> None:
        self.done += 1
        self.ran += status == "ran"
        self._draw()

    def frame(self, outcome: FrameOutcome, remaining: int = 0) -> None:
        self.done += remaining
        self.finished += 1
        self.failed += not outcome.ok
        if self.enabled and not self.live:
            state = "ok" if outcome.ok else f"FAILED at node '{outcome.node}'"
            sys.stderr.write(f"frame {self.finished}/{self.frames} {outcome.name}: {state} ({self.done}/{self.total} stages)\n")
        self._draw()

    def _draw(self) -> None:
        if not self.live:
            return
        width = 30
        filled = int(width * self.done / max(self.total, 1))
        sys.stderr.write(
            f"\r[{'#' * filled}{'.' * (width - filled)}] {self.done}/{self.total} stages, "
            f"frames {self.finished}/{self.frames} done ({self.failed} failed), {self.ran} ran\033[K"
        )
        if self.finished == self.frames:
            sys.stderr.write("\n")
        sys.stderr.flush()


class _FrameState:
    def __init__(self, frame: Frame, store: LocalZarrStore, targets: Iterable[str] | None) -> None:
        self.frame = frame
        self.targets = list(targets) if targets else None
        self.order = _prepare(frame.graph, targets)
        self.exports = list(targets) if targets else [n for n in frame.graph.outputs if n in self.order]
        self.execution = _Execution(frame.graph, store, None, self.order, keep=set(self.exports))
        self.pending = list(self.order)
        self.waiting = 0
        self.outcome: FrameOutcome | None = None


# A worker killed mid-task leaves its semaphores to multiprocessing's resource tracker, which removes
# them and says so on stderr at exit: the clean-up working, not a fault. The tracker is a process of
# its own, started with this interpreter's -W options, so the filter goes there.
_TRACKER_FILTER = "ignore:resource_tracker:UserWarning"


def _quiet_resource_tracker() -> None:
    if _TRACKER_FILTER not in sys.warnoptions:
        sys.warnoptions.append(_TRACKER_FILTER)


class _PoolBackend:
    """A process pool; a dead worker breaks the pool, which is rebuilt and the tasks in flight resubmitted."""

    def __init__(self, workers: int) -> None:
        import multiprocessing

        self.workers = workers
        _quiet_resource_tracker()
        self.context = multiprocessing.get_context("spawn")  # no fork of a process holding threads
        self.pool = ProcessPoolExecutor(workers, mp_context=self.context)
        self.dashboard = None
        # Workers inherit the environment when they start: each gets its share of the cores for the
        # thread pools of the libraries it loads, instead of every worker starting one thread per core.
        share = str(max(1, (os.cpu_count() or 1) // workers))
        self._saved = {name: os.environ.get(name) for name in _THREAD_VARIABLES}
        os.environ.update(dict.fromkeys(_THREAD_VARIABLES, share))

    def _rebuild(self) -> None:
        self.pool.shutdown(wait=False, cancel_futures=True)
        self.pool = ProcessPoolExecutor(self.workers, mp_context=self.context)

    def submit(self, root: str, task: Task):
        try:
            return self.pool.submit(run_task, root, task)
        except BrokenProcessPool:  # broken since the last wait: its futures report it there
            self._rebuild()
            return self.pool.submit(run_task, root, task)

    def wait(self, futures: set) -> list[tuple[Any, dict[str, Any] | None]]:
        done, _ = wait(futures, return_when=FIRST_COMPLETED)
        results = []
        for future in done:
            try:
                results.append((future, future.result()))
            except (BrokenProcessPool, CancelledError):
                results.append((future, None))  # a worker died (or its pool was replaced): retry
        if any(r is None for _, r in results) and getattr(self.pool, "_broken", False):
            self._rebuild()
        return results

    def close(self) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)
        for name, value in self._saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


class _DaskBackend:
    """A Dask distributed client: a LocalCluster of ``workers`` processes, or an existing ``scheduler``."""

    def __init__(self, workers: int | None, scheduler: str | None) -> None:
        try:
            from distributed import Client, LocalCluster, as_completed
        except ImportError as exc:
            raise DagpipeError(f"--executor dask needs Dask: pip install 'dagpipe[dask]' ({exc})") from None
        self.cluster = None
        if scheduler:
            try:
                self.client = Client(scheduler, timeout="10s")
            except (OSError, TimeoutError) as exc:
                raise DagpipeError(f"cannot reach the Dask scheduler at {scheduler}: {exc}") from None
        else:
            self.cluster = _start_cluster(LocalCluster, workers or 1)
            self.client = Client(self.cluster)
        self.dashboard = self.client.dashboard_link
        self.completed = as_completed()

    def submit(self, root: str, task: Task):
        future = self.client.submit(run_task, root, task, key=f"{task.node.stage.name}-{task.key}", pure=False)
        self.completed.add(future)
        return future

    def wait(self, futures: set) -> list[tuple[Any, dict[str, Any] | None]]:
        future = next(self.completed)
        try:
            return [(future, future.result())]
        except Exception as exc:  # KilledWorker after Dask's own retries, a lost connection...
            return [(future, {"key": "", "error": f"the task failed on the cluster: {type(exc).__name__}: {exc}", "exit_code": 1})]

    def close(self) -> None:
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()


CLUSTER_START_ATTEMPTS = 3


def _start_cluster(cluster_type: type, workers: int):
    """A LocalCluster of ``workers`` processes, everything it opens bound to loopback.

    A worker that dies while the cluster starts (``Nanny failed to
    start``, a start-up timeout) fails the start, not the run: it is tried
    again, and after :data:`CLUSTER_START_ATTEMPTS` failures reported as
    an error that names the cause.
    """
    _quiet_resource_tracker()
    failure: Exception | None = None
    for attempt in range(1, CLUSTER_START_ATTEMPTS + 1):
        try:
            # the dashboard binds every interface with ":0"; it shows task names, keys and paths
            return cluster_type(
                n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                dashboard_address="127.0.0.1:0", silence_logs=logging.CRITICAL,
            )
        except Exception as exc:  # noqa: BLE001 - distributed raises RuntimeError, TimeoutError, OSError...
            failure = exc
            log.warning("the local Dask cluster failed to start (attempt %d of %d): %s: %s", attempt, CLUSTER_START_ATTEMPTS, type(exc).__name__, exc)
    raise DagpipeError(
        f"cannot start a local Dask cluster of {workers} worker{'s' * (workers != 1)} "
        f"({CLUSTER_START_ATTEMPTS} attempts): {type(failure).__name__}: {str(failure).rstrip('.')}. "
        "Check that worker processes can start here (memory, process limits, a Dask preload), "
        "or run with --executor processes or on an existing cluster (--scheduler)"
    )


def run_frames(
    frames: list[Frame],
    cache: str | os.PathLike[str] | LocalZarrStore | None = None,
    *,
    executor: ExecutorName = "local",
    workers: int | None = None,
    scheduler: str | None = None,
    targets: Iterable[str] | None = None,
    out_dir: str | os.PathLike[str] | None = None,
    progress: bool = True,
    retries: int = 2,
    on_start: Callable[[str | None], None] | None = None,
) -> FramesResult:
    """Run every frame; outputs of frame F go to ``out_dir/F``. Failing frames are reported, not raised.

    ``on_start`` is called with the Dask dashboard address once a cluster is up.
    """
    store = cache if isinstance(cache, LocalZarrStore) else open_store(cache)
    check_out_dir(out_dir, store)
    out = Path(out_dir) if out_dir is not None else None
    # a frame's graph is called "<graph>.<frame>"; a graph run as one frame keeps its name
    name = (frames[0].graph.name.removesuffix(f".{frames[0].name}") if frames[0].name else frames[0].graph.name) if frames else ""
    targets = list(targets) if targets else None
    states = [_FrameState(f, store, targets) for f in frames]  # every frame's files checked before anything runs
    bar = Progress(len(frames), sum(len(s.order) for s in states), progress)
    start = time.perf_counter()
    if executor == "local":
        outcomes = [_run_local(s, store, out, bar) for s in states]
        return FramesResult(name, outcomes, executor, time.perf_counter() - start, out)

    def start_backend():
        backend = _PoolBackend(workers or os.cpu_count() or 1) if executor == "processes" else _DaskBackend(workers, scheduler)
        if on_start is not None:
            on_start(backend.dashboard)
        return backend

    backend = _LazyBackend(start_backend)
    try:
        _drive(states, store, backend, bar, retries, out)
    finally:
        backend.close()
    outcomes = [s.outcome for s in states]
    return FramesResult(name, outcomes, executor, time.perf_counter() - start, out, backend.dashboard)


class _LazyBackend:
    """Starts the pool or cluster on the first cache miss: a fully cached run starts nothing."""

    def __init__(self, start: Callable[[], Any]) -> None:
        self._start, self._backend = start, None

    @property
    def dashboard(self) -> str | None:
        return None if self._backend is None else self._backend.dashboard

    def submit(self, root: str, task: Task):
        if self._backend is None:
            self._backend = self._start()
        return self._backend.submit(root, task)

    def wait(self, futures: set):
        return self._backend.wait(futures)

    def close(self) -> None:
        if self._backend is not None:
            self._backend.close()


def _frame_dir(out: Path | None, frame: Frame) -> Path | None:
    """A frame's outputs go to ``out/<frame>``; a graph run as its own single frame (name "") to ``out``."""
    if out is None:
        return None
    return out / safe_component(frame.name) if frame.name else out


def _run_local(state: _FrameState, store: LocalZarrStore, out: Path | None, bar: Progress) -> FrameOutcome:
    counted: dict[str, str] = {}

    def report(node_report: NodeReport, index: int, total: int) -> None:
        if node_report.status != "running":
            counted[node_report.id] = node_report.status
            bar.node(node_report.status)

    frame = state.frame
    try:
        result = run(frame.graph, store, targets=state.targets, out_dir=_frame_dir(out, frame), reporter=report)
    except DagpipeError as exc:
        outcome = FrameOutcome(
            frame.name, error=f"frame '{frame.name}': {exc}", exit_code=exc.exit_code, node=getattr(exc, "node", None), status=counted
        )
        bar.frame(outcome, remaining=len(state.order) - len(counted))
        return outcome
    outcome = FrameOutcome(frame.name, result=result)
    bar.frame(outcome)
    return outcome


def _finish_frame(state: _FrameState, out: Path | None) -> FrameOutcome:
    execution = state.execution
    execution.reports = {n: execution.reports[n] for n in state.order if n in execution.reports}
    result = finish(execution, state.frame.graph, state.exports, _frame_dir(out, state.frame))
    return FrameOutcome(state.frame.name, result=result)


def _drive(states: list[_FrameState], store: LocalZarrStore, backend, bar: Progress, retries: int, out: Path | None) -> None:
    root = str(store.root)
    waiters: dict[str, list[tuple[_FrameState, str]]] = {}
    tasks: dict[str, Task] = {}
    attempts: dict[str, int] = {}
    futures: dict[Any, str] = {}
    queue: deque[str] = deque()  # tasks to submit, in the order they became ready
    suspects: set[str] = set()  # tasks in flight when a worker died
    alone: set[str] = set()  # suspects running alone (their death is their own)

    def fail(state: _FrameState, node_id: str, message: str, exit_code: int) -> None:
        if state.outcome is not None:
            return
        status = {n: r.status for n, r in state.execution.reports.items() if r.status in ("ran", "cached")}
        state.outcome = FrameOutcome(
            state.frame.name, error=f"frame '{state.frame.name}': {message}", exit_code=exit_code, node=node_id, status=status
        )
        state.pending.clear()
        state.execution.commit()  # keep the records of what this frame did compute
        bar.frame(state.outcome, remaining=len(state.order) - len(state.execution.infos))

    def advance(state: _FrameState) -> None:
        execution = state.execution
        progressed = True
        while progressed and state.outcome is None:
            progressed = False
            for node_id in list(state.pending):
                node = state.frame.graph.nodes[node_id]
                if any(ref.node not in execution.infos for ref in node.inputs.values()):
                    continue
                state.pending.remove(node_id)
                progressed = True
                try:
                    parts = execution.key_for(node)
                except InputError as exc:
                    fail(state, node_id, str(exc), exc.exit_code)
                    return
                info, report = execution.note(node, parts)
                if info is not None:
                    bar.node("cached")
                    continue
                state.waiting += 1
                if parts.key not in waiters:
                    inputs = {port: (execution.infos[ref.node].key, ref.output or "") for port, ref in node.inputs.items()}
                    graph = state.frame.graph
                    tasks[parts.key] = Task(parts.key, node, parts, graph.name, graph.file, dict(inputs))
                    queue.append(parts.key)
                waiters.setdefault(parts.key, []).append((state, node_id))
        if state.outcome is None and not state.pending and state.waiting == 0:
            try:
                state.outcome = _finish_frame(state, out)
            except DagpipeError as exc:  # its outputs cannot be written: this frame fails, the others go on
                state.outcome = FrameOutcome(state.frame.name, error=f"frame '{state.frame.name}': {exc}", exit_code=exc.exit_code)
            bar.frame(state.outcome)

    def pump() -> None:
        """Submit queued tasks; while a worker death is unexplained, one suspect at a time."""
        while queue:
            if suspects:
                if futures:
                    return
                key = next(k for k in queue if k in suspects)
                queue.remove(key)
                alone.add(key)
                futures[backend.submit(root, tasks[key])] = key
                return
            key = queue.popleft()
            futures[backend.submit(root, tasks[key])] = key

    for state in states:
        advance(state)
    pump()
    while futures:
        for future, result in backend.wait(set(futures)):
            key = futures.pop(future)
            if result is None:
                # A dead worker fails every task in flight in its pool, not only its own: those
                # become suspects, rerun one at a time; only a task that dies alone is charged.
                if key in alone:
                    attempts[key] = attempts.get(key, 0) + 1
                if attempts.get(key, 0) <= retries:
                    log.warning("a worker died while computing %s; retrying (%d/%d)", key, attempts.get(key, 0), retries)
                    suspects.add(key)
                    alone.discard(key)
                    queue.appendleft(key)
                    continue
                result = {"key": key, "error": f"the worker died {attempts[key]} times computing this node", "exit_code": 1}
            suspects.discard(key)
            alone.discard(key)
            first = True
            for state, node_id in waiters.pop(key, []):
                state.waiting -= 1
                if state.outcome is not None:
                    continue
                if "error" in result:
                    fail(state, node_id, result["error"], result["exit_code"])
                    continue
                try:
                    info = store.lookup(key)
                except CorruptEntry as exc:
                    info = None
                    log.warning("entry %s written by a worker is corrupt: %s", key, exc.reason)
                if info is None:
                    fail(state, node_id, f"the worker reported node '{node_id}' done but its entry {key} is not in the cache", 1)
                    continue
                execution = state.execution
                execution.found(state.frame.graph.nodes[node_id], info)
                report = execution.reports[node_id]
                # a computation several frames share ran once: the others read it
                report.status = "ran" if result.get("ran") and first else "cached"
                report.seconds = float(result.get("seconds") or 0.0) if report.status == "ran" else 0.0
                if report.status == "ran":
                    for part, seconds in (result.get("timings") or {}).items():
                        report.add(part, seconds)
                first = False
                bar.node(report.status)
                advance(state)
        pump()
