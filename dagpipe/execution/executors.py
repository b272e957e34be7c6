"""Running the frames of a dataset: in this process, in a process pool, or on Dask.

:func:`run_frames` hands every frame to the one scheduling loop
(:class:`dagpipe.execution.scheduler.Scheduler`) with an executor: in this process
(``local``), a process pool (``processes``) or Dask distributed (``dask``).
A pool or Dask worker loads the task's inputs from the shared cache, runs
the stage, writes the entry into the cache (atomically, as every write)
and returns its key only: arrays never pass through the driver or a
scheduler.

Faults: a worker that dies mid-task leaves at most a temporary directory
(never a readable entry) and the task is retried (``retries`` times; Dask
reschedules it itself); a stage error fails that frame only, named in the
result, and every other frame goes on. A re-run computes only what is
missing.
"""

from __future__ import annotations

import json
import logging
import multiprocessing
import os
import platform
import socket
import statistics
import struct
import sys
import time
from concurrent.futures import FIRST_COMPLETED, CancelledError, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Collection, Hashable, Iterable, Literal, Mapping, cast
from urllib.parse import urlsplit

from dagpipe.cache import Cache, open_cache
from dagpipe.cache.runs import new_run_id
from dagpipe.errors import CorruptEntry, DagpipeError, InputError, OutputError
from dagpipe.execution.compute import RunResult, check_out_dir, compute_entry
from dagpipe.execution.hooks import Hook, Hooks, RunStart, node_events
from dagpipe.execution.records import keep_record, record_of_run, recording, run_record
from dagpipe.execution.scheduler import Executor, FrameOutcome, FrameProgress, InlineExecutor, Scheduler, Task, TaskResult, frame_dir
from dagpipe.fileio import write_text
from dagpipe.model.dataset import Frame, aggregate_metrics
from dagpipe.model.keys import stage_code
from dagpipe.tables import columns_of, render, scalars

__all__ = ["Task", "run_task", "run_frames", "FramesResult", "FrameOutcome", "PoolExecutor", "DaskExecutor", "TLSFiles"]

log = logging.getLogger("dagpipe")

ExecutorName = Literal["local", "processes", "dask"]

# the thread pools of OpenMP, BLAS and numba read these when they start
_THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")


_CACHES: dict[tuple[Any, ...], Cache] = {}  # a worker's caches, by what they are: their memos serve every task


def run_task(cache: Cache, task: Task) -> TaskResult:
    """Compute ``task`` into ``cache`` unless it is there already (runs on a worker); what became of it,
    a failure as text (so any executor can carry it)."""
    cache = _CACHES.setdefault((type(cache.store).__name__, str(cache.root), cache.url, cache.store.read_only), cache)
    store = cache.store
    result = TaskResult(task.key, host=platform.node(), pid=os.getpid())
    try:
        try:
            found = store.lookup(task.key)
        except CorruptEntry:
            store.delete(task.key)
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
            _, _, timings = compute_entry(store, task.node, task.parts, values, graph_name=task.graph_name, graph_file=task.graph_file)
            cache.flush_memos()
            result.ran, result.seconds, result.timings = True, timings["compute"], timings
    except CorruptEntry as exc:
        store.delete(exc.key)
        message = f"an input's cache entry {exc.key} was corrupt ({exc.reason}); it is discarded: run again to recompute it"
        return TaskResult.failed(task.key, message)
    except DagpipeError as exc:
        return TaskResult(task.key, error=str(exc), exit_code=exc.exit_code)  # as text: it travels back from the worker
    except Exception as exc:  # noqa: BLE001 - a bug, not a stage failure (compute_entry wraps those)
        return TaskResult.failed(task.key, f"{type(exc).__name__}: {exc}")
    return result


@dataclass
class FramesResult:
    graph: str
    frames: list[FrameOutcome]
    executor: str
    seconds: float
    out_dir: Path | None = None
    dashboard: str | None = None
    # the frames' JSON records, when they are all that is kept of them (a live run keeps no frame's values)
    records: list[dict[str, Any]] | None = None
    run_id: str | None = None  # its record in the cache's runs

    def frame_records(self) -> list[dict[str, Any]]:
        return self.records if self.records is not None else [f.as_json() for f in self.frames]

    @property
    def aggregate(self) -> dict[str, dict[str, float]]:
        return aggregate_metrics([f["metrics"] for f in self.frame_records() if f["status"] == "ok"])

    @property
    def timing(self) -> dict[str, float | int | None]:
        """The frames' latencies (from the run's first work on a frame to its end), the first frame apart (it
        pays the imports and compilations), and the throughput after it: frames per second between the first
        frame's end and the last's. Over the frames that succeeded (a failed frame ends early: counted, it would
        shorten the latencies); ``frames`` is how many."""
        records = [f for f in self.frame_records() if f["status"] == "ok"]
        latencies = [f["latency_s"] for f in records if f.get("latency_s") is not None]
        ends = sorted(f["finished_s"] for f in records if f.get("finished_s") is not None)
        span = ends[-1] - ends[0] if len(ends) > 1 else 0.0
        return {
            "frames": len(records),
            "first_latency_s": latencies[0] if latencies else None,
            "median_latency_s": round(statistics.median(latencies[1:]), 3) if len(latencies) > 1 else None,
            "max_latency_s": max(latencies[1:]) if len(latencies) > 1 else None,
            "frames_per_s": round((len(ends) - 1) / span, 3) if span > 0 else None,
        }

    @property
    def exit_code(self) -> int:
        return max((f.exit_code for f in self.frames), default=0)

    def _rows(self) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:

        frames = self.frame_records()
        rows = [
            {"frame": f["name"] or self.graph, "status": f["status"], "ran": f["ran"], "cached": f["cached"], **scalars(f["metrics"])}
            for f in frames
        ]
        return rows, [{"metric": k, **v} for k, v in self.aggregate.items()]

    def tables(self, markdown: bool = False) -> tuple[str, str]:
        """The per-frame table and the table of metrics aggregated over frames, as text (or Markdown)."""
        rows, aggregate = self._rows()
        form = 1 if markdown else 0
        return render(rows, columns_of(rows))[form], render(aggregate, ["metric", "mean", "median", "min", "max", "frames"])[form]

    def write(self, out_dir: Path) -> None:
        """``dataset.json`` and ``frames.md`` in ``out_dir``, for a dataset (a single graph's run writes neither)."""
        try:
            out_dir.mkdir(parents=True, exist_ok=True)
            records = self.frame_records()
            if len(records) > 1 or records[0]["name"]:
                frames, aggregate = self.tables(markdown=True)
                write_text(out_dir / "dataset.json", json.dumps(self.as_json(), indent=1, allow_nan=True))
                write_text(out_dir / "frames.md", frames + "\n\n" + aggregate + "\n")
        except OSError as exc:
            raise OutputError(f"cannot write the dataset summary: {exc.strerror or exc}", path=str(out_dir)) from None

    def as_json(self) -> dict[str, Any]:
        return {
            "graph": self.graph,
            "executor": self.executor,
            "frames": self.frame_records(),
            "aggregate": self.aggregate,
            "seconds": round(self.seconds, 3),
            "timing": self.timing,
            "out_dir": None if self.out_dir is None else str(self.out_dir),
            "dashboard": self.dashboard,
        }


# A worker killed mid-task leaves its semaphores to multiprocessing's resource tracker, which removes
# them and says so on stderr at exit: the clean-up working, not a fault. The tracker is a process of
# its own, started with this interpreter's -W options, so the filter goes there.
_TRACKER_FILTER = "ignore:resource_tracker:UserWarning"


def _quiet_resource_tracker() -> None:
    if _TRACKER_FILTER not in sys.warnoptions:
        sys.warnoptions.append(_TRACKER_FILTER)


class PoolExecutor(Executor):
    """A process pool; a dead worker breaks the pool, which is rebuilt and the tasks in flight resubmitted."""

    def __init__(self, cache: Cache, workers: int) -> None:

        self.cache = cache
        self.workers = self.capacity = workers
        _quiet_resource_tracker()
        self.context = multiprocessing.get_context("spawn")  # no fork of a process holding threads
        self.pool = ProcessPoolExecutor(workers, mp_context=self.context)
        # Workers inherit the environment when they start: each gets its share of the cores for the
        # thread pools of the libraries it loads, instead of every worker starting one thread per core.
        share = str(max(1, (os.cpu_count() or 1) // workers))
        self._saved = {name: os.environ.get(name) for name in _THREAD_VARIABLES}
        os.environ.update(dict.fromkeys(_THREAD_VARIABLES, share))

    def _rebuild(self) -> None:
        self.pool.shutdown(wait=False, cancel_futures=True)
        self.pool = ProcessPoolExecutor(self.workers, mp_context=self.context)

    def submit(self, task: Task, inputs: Callable[[], Mapping[str, Any]]) -> Hashable:
        try:
            return self.pool.submit(run_task, self.cache, task)
        except BrokenProcessPool:  # broken since the last wait: its futures report it there
            self._rebuild()
            return self.pool.submit(run_task, self.cache, task)

    def wait(self, futures: Collection[Hashable]) -> list[tuple[Hashable, TaskResult | None]]:
        done, _ = wait(cast("Collection[Future[TaskResult]]", futures), return_when=FIRST_COMPLETED)
        results: list[tuple[Hashable, TaskResult | None]] = []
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


def check_scheduler_address(address: str) -> str:
    """``address`` if it is a Dask scheduler's ``tcp://HOST:PORT`` or ``tls://HOST:PORT``; else ValueError saying why.

    A user and password in it are refused without being repeated (a scheduler takes certificates, not
    passwords); a web address is taken for the dashboard it probably is.
    """
    scheme, _, rest = address.partition("://")
    if "@" in rest.split("/", 1)[0]:  # before anything else is parsed, so that no message repeats the password
        shown = f"{scheme}://***@{rest.split('/', 1)[0].rpartition('@')[2]}"
        raise ValueError(f"--scheduler {shown}: a scheduler address holds no user or password; use --tls-* certificates")
    try:
        parts = urlsplit(address)
        port = parts.port
    except ValueError as exc:
        raise ValueError(f"--scheduler {address!r} is not an address ({exc}): give tcp://HOST:PORT or tls://HOST:PORT") from None
    if parts.scheme in ("http", "https"):
        raise ValueError(
            f"--scheduler {address} is a web address (a dashboard's, by default port 8787): the scheduler itself "
            "listens on tcp://HOST:8786 (or tls://)"
        )
    if parts.scheme not in ("tcp", "tls"):
        what = f"the {parts.scheme}:// protocol" if parts.scheme else "no protocol"
        raise ValueError(f"--scheduler {address!r} has {what}: give tcp://HOST:PORT or tls://HOST:PORT")
    if not parts.hostname or port is None:
        raise ValueError(f"--scheduler {address!r} needs a host and a port: tcp://HOST:PORT (8786 by default)")
    return address


_PROBE_S = 5.0


_MAX_FIRST_MESSAGE = 1 << 26  # a scheduler's handshake is a few hundred bytes


def probe_scheduler(address: str, timeout_s: float = _PROBE_S) -> None:
    """Raise DagpipeError unless something at ``tcp://`` ``address`` greets as a Dask scheduler does.

    A scheduler writes its handshake as soon as a connection is accepted, a message whose first 8 bytes
    are its length; a web server waits for a request, another service greets otherwise (the length it
    would read could be exabytes). Connects and reads with ``timeout_s`` each, so nothing hangs.
    """
    parts = urlsplit(address)
    try:
        sock = socket.create_connection((parts.hostname, parts.port), timeout=timeout_s)
    except OSError as exc:  # refused, unreachable, or no answer to the connection itself in time
        raise DagpipeError(f"cannot reach the Dask scheduler at {address}: {exc.strerror or exc}") from None
    greeting = b""
    with sock:
        try:
            while len(greeting) < 8:
                chunk = sock.recv(8 - len(greeting))
                if not chunk:
                    break
                greeting += chunk
        except TimeoutError:
            raise DagpipeError(
                f"{address} accepted a connection but sent nothing in {timeout_s:g} s, as a Dask scheduler does at once: "
                "is it a web server (the dashboard is http://…:8787) or another service?"
            ) from None
        except OSError as exc:
            raise DagpipeError(f"the connection to {address} failed: {exc.strerror or exc}") from None
    if len(greeting) < 8:
        raise DagpipeError(f"{address} closed the connection without the greeting a Dask scheduler sends")
    (length,) = struct.unpack("<Q", greeting)
    if not 0 < length <= _MAX_FIRST_MESSAGE:
        shown = greeting.decode("ascii", "replace").encode("unicode_escape").decode()
        raise DagpipeError(f"{address} is not a Dask scheduler: it greets with {shown!r}, not a scheduler's handshake")


class DaskExecutor(Executor):
    """A Dask distributed client: a LocalCluster of ``workers`` processes, or an existing ``scheduler``."""

    def __init__(self, cache: Cache, workers: int | None, scheduler: str | None, tls: "TLSFiles | None" = None) -> None:
        try:
            from distributed import Client, LocalCluster, as_completed  # lazy, for start-up: Dask
        except ImportError as exc:
            raise DagpipeError(f"--executor dask needs Dask: pip install 'dagpipe[dask]' ({exc})") from None
        self.cache = cache
        self.cluster = None
        if scheduler:
            scheduler = check_scheduler_address(scheduler)
            security = tls.security() if tls is not None else None
            if scheduler.startswith("tls://") and security is None:
                raise DagpipeError(f"the scheduler {scheduler} speaks TLS: give --tls-ca-file, --tls-cert and --tls-key")
            if scheduler.startswith("tcp://"):
                probe_scheduler(scheduler)
            try:
                self.client = Client(scheduler, timeout="10s", security=security)
            except (OSError, TimeoutError) as exc:
                raise DagpipeError(f"cannot reach the Dask scheduler at {scheduler}: {exc}") from None
        else:
            self.cluster = _start_cluster(LocalCluster, workers or 1)
            self.client = Client(self.cluster)
        self.completed = as_completed()
        # As a pool's: a worker that frees up must take the earliest frame's next task, which the loop
        # submits only once the task before it is done; a worker handed every frame's first task at once
        # would start the next frame's instead (priorities order only what is queued).
        self.capacity = sum(self.client.nthreads().values()) or None

    @property
    def dashboard(self) -> str | None:
        link = self.client.dashboard_link
        return None if link is None else str(link)

    def submit(self, task: Task, inputs: Callable[[], Mapping[str, Any]]) -> Hashable:
        # Dask runs the highest priority first: the earliest frame's tasks
        future = self.client.submit(run_task, self.cache, task, key=f"{task.node.stage.name}-{task.key}", pure=False, priority=-task.order)
        self.completed.add(future)
        return future

    def wait(self, futures: Collection[Hashable]) -> list[tuple[Hashable, TaskResult | None]]:
        future = next(self.completed)
        try:
            return [(future, future.result())]
        except Exception as exc:  # noqa: BLE001 - KilledWorker after Dask's own retries, a lost connection...
            return [(future, TaskResult.failed("", f"the task failed on the cluster: {type(exc).__name__}: {exc}"))]

    def close(self) -> None:
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()


@dataclass(frozen=True)
class TLSFiles:
    """The files of a TLS connection to a Dask scheduler: the certificate authority's certificate, and this
    client's certificate and private key (PEM). Only their paths are kept; distributed reads them."""

    ca_file: str
    cert: str
    key: str

    def security(self) -> Any:
        from distributed import Security  # lazy, for start-up: Dask

        for label, path in (("--tls-ca-file", self.ca_file), ("--tls-cert", self.cert), ("--tls-key", self.key)):
            if not Path(path).is_file():
                raise InputError("file not found", field=label, file=path)
        return Security(tls_ca_file=self.ca_file, tls_client_cert=self.cert, tls_client_key=self.key, require_encryption=True)


CLUSTER_START_ATTEMPTS = 3


def _start_cluster(cluster_type: type, workers: int) -> Any:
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
                n_workers=workers,
                threads_per_worker=1,
                processes=True,
                host="127.0.0.1",
                dashboard_address="127.0.0.1:0",
                silence_logs=logging.CRITICAL,
            )
        except Exception as exc:  # noqa: BLE001 - distributed raises RuntimeError, TimeoutError, OSError...
            failure = exc
            log.warning(
                "the local Dask cluster failed to start (attempt %d of %d): %s: %s",
                attempt,
                CLUSTER_START_ATTEMPTS,
                type(exc).__name__,
                exc,
            )
    raise DagpipeError(
        f"cannot start a local Dask cluster of {workers} worker{'s' * (workers != 1)} "
        f"({CLUSTER_START_ATTEMPTS} attempts): {type(failure).__name__}: {str(failure).rstrip('.')}. "
        "Check that worker processes can start here (memory, process limits, a Dask preload), "
        "or run with --executor processes or on an existing cluster (--scheduler)"
    )


def run_frames(
    frames: list[Frame],
    cache: str | os.PathLike[str] | Cache | None = None,
    *,
    executor: ExecutorName = "local",
    workers: int | None = None,
    scheduler: str | None = None,
    targets: Iterable[str] | Mapping[str, Iterable[str] | None] | None = None,
    out_dir: str | os.PathLike[str] | None = None,
    retries: int = 2,
    hooks: Hook | Iterable[Hook] | None = None,
    tls: TLSFiles | None = None,
    after: RunResult | None = None,
    pool: Executor | None = None,
    record: bool = True,
) -> FramesResult:
    """Run every frame; outputs of frame F go to ``out_dir/F``. Failing frames are reported, not raised.

    ``targets``: the nodes to run (and what they need) in every frame, or per frame name (frames of
    different graphs: an ablation's variants). ``hooks`` hear each node, each frame as it ends and the
    pool or cluster once it is up (:mod:`dagpipe.execution.hooks`), and the run's start and end when it
    keeps its own record. ``pool``: an executor
    already open (:func:`open_executor`) that several calls share, which the caller closes; the
    executor options are then its own.
    ``after`` is the run of the frame just before ``frames[0]`` (an earlier
    call's), for the nodes wired to the previous frame (``previous:``).
    ``record``: keep the run's record in the cache's runs (:mod:`dagpipe.execution.records`); a study that runs
    many keeps one of its own instead.
    """
    cache = open_cache(cache)
    if executor != "local" and not cache.shared:
        raise DagpipeError(
            f"--executor {executor} needs a cache its workers can open (a directory, or an object store such as s3://); "
            "this cache lives in this process's memory"
        )
    check_out_dir(out_dir, cache)
    out = Path(out_dir) if out_dir is not None else None
    # a frame's graph is called "<graph>.<frame>"; a graph run as one frame keeps its name
    name = (frames[0].graph.name.removesuffix(f".{frames[0].name}") if frames[0].name else frames[0].graph.name) if frames else ""
    per_frame = dict(targets) if isinstance(targets, Mapping) else {f.name: targets for f in frames}
    started = time.time()
    run_id = new_run_id(started)
    keeps = record and bool(frames) and not cache.store.read_only
    runs = [
        FrameProgress(f, cache, list(per_frame.get(f.name) or []) or None, run_id if keeps else None) for f in frames
    ]  # every frame's files checked before anything runs
    for run in runs:  # and where its outputs go: never into the cache, not through a link into it
        check_out_dir(frame_dir(out, run.frame), cache)
    watch = Hooks.of(hooks)
    record = record and bool(frames)
    # a graph run as its own single frame (on a pool or cluster) is a graph's run, recorded as dagpipe.run records one
    kind = "run" if len(frames) == 1 and not frames[0].name else "frames"
    if record:
        watch.run_started(RunStart(run_id, kind, name, len(frames), sum(len(r.order) for r in runs)))
    start = time.perf_counter()

    def frame_done(run: FrameProgress) -> None:
        assert run.outcome is not None
        watch.frame_finished(run.outcome)

    def made(error: str | None = None, result: FramesResult | None = None) -> dict[str, Any]:
        outcomes = [r.outcome for r in runs if r.outcome is not None]
        parts = [{**o.as_json(), **(record_of_run(o.result) if o.result is not None else {})} for o in outcomes]
        body: dict[str, Any] = {"executor": executor, "out_dir": None if out is None else str(out)}
        if kind == "run":
            body.update({k: v for k, v in (parts[0] if parts else {}).items() if k in ("stages", "metrics", "outputs")})
        else:
            body["frames"] = parts
            if result is not None:
                body.update(aggregate=result.aggregate, timing=result.timing)
        seconds = time.perf_counter() - start
        return run_record(run_id, kind, name, started, seconds, graph=frames[0].graph, error=error, **body)

    # the cluster would not start, Ctrl-C: recorded, and the hooks hear the end
    with recording(cache, made if record else None, watch) as run_log:
        chosen = (
            pool
            if pool is not None
            else open_executor(cache, executor, workers=workers, scheduler=scheduler, tls=tls, on_start=watch.executor_started)
        )
        try:
            Scheduler(cache, chosen, retries=retries, out=out, on_node=node_events(watch), on_frame=frame_done).run(
                runs, after=None if after is None else after.execution
            )
            dashboard = chosen.dashboard  # read while the client is open: a closed one no longer knows
        finally:
            if pool is None:
                chosen.close()
    outcomes = cast("list[FrameOutcome]", [r.outcome for r in runs])
    assert all(o is not None for o in outcomes), "the scheduler left a frame without an outcome"
    result = FramesResult(name, outcomes, executor, time.perf_counter() - start, out, dashboard)
    if record:
        failed = [o.name for o in outcomes if not o.ok]
        error = f"{len(failed)} of {len(outcomes)} frames failed: {', '.join(failed[:10])}" if failed else None
        result.run_id = keep_record(cache, lambda: made(error, result), run_log, watch)
    return result


def open_executor(
    cache: Cache,
    executor: ExecutorName = "local",
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    tls: TLSFiles | None = None,
    on_start: Callable[[str | None], None] | None = None,
) -> Executor:
    """The executor ``executor`` names, for ``cache``: in this process, or a pool or cluster started on the
    first cache miss (a fully cached run starts nothing). Close it when done."""
    if executor == "local":
        return InlineExecutor(cache)
    processes = workers or os.cpu_count() or 1

    def start() -> Executor:
        started = PoolExecutor(cache, processes) if executor == "processes" else DaskExecutor(cache, workers, scheduler, tls)
        if on_start is not None:
            on_start(started.dashboard)
        return started

    return _LazyExecutor(start, processes if executor == "processes" else None)


class _LazyExecutor(Executor):
    """Starts the pool or cluster on the first cache miss: a fully cached run starts nothing."""

    def __init__(self, start: Callable[[], Executor], capacity: int | None) -> None:
        self._start = start
        self._executor: Executor | None = None
        self._capacity = capacity  # a pool's, known before it starts; a cluster's once it is up

    @property
    def capacity(self) -> int | None:  # type: ignore[override]  # read-only here: the started executor's, or the pool's known one
        return self._capacity if self._executor is None else self._executor.capacity

    @property
    def dashboard(self) -> str | None:
        return None if self._executor is None else self._executor.dashboard

    def submit(self, task: Task, inputs: Callable[[], Mapping[str, Any]]) -> Hashable:
        if self._executor is None:
            self._executor = self._start()
        return self._executor.submit(task, inputs)

    def wait(self, handles: Collection[Hashable]) -> list[tuple[Hashable, TaskResult | None]]:
        assert self._executor is not None
        return self._executor.wait(handles)

    def close(self) -> None:
        if self._executor is not None:
            self._executor.close()
