"""What running one graph's nodes is made of: the execution state of a frame (keys, entries found,
outputs held), computing one node's entry with its warnings and logs, the reports of its nodes,
the run's result, and the checks a run makes before it starts.

The scheduler (:mod:`dagpipe.execution.scheduler`) drives these; the run facade
(:mod:`dagpipe.execution.runner`) starts it.
"""

from __future__ import annotations

import json
import logging
import os
import platform
import threading
import time
import warnings
from contextlib import contextmanager
from dataclasses import dataclass, field
from functools import lru_cache
from html import escape
from importlib import metadata
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Literal, Mapping

from dagpipe.cache import Cache
from dagpipe.cache.store import EntryInfo, Store
from dagpipe.errors import CacheError, CorruptEntry, DagpipeError, GraphError, InputError, OutputError, Problem, StageError, quote
from dagpipe.fileio import staged
from dagpipe.model.dataset import expand_frames
from dagpipe.model.graph import Graph, Node, did_you_mean, node_records
from dagpipe.model.keys import KeyParts, key_parts
from dagpipe.model.primitives import file_fields
from dagpipe.model.units import check_resolved
from dagpipe.tables import numeric

__all__ = [
    "Execution",
    "NodeReport",
    "RunResult",
    "Status",
    "check_files",
    "check_out_dir",
    "check_targets",
    "compute_entry",
    "explain",
    "export_outputs",
    "writing_outputs",
    "finish",
    "prepare",
]

log = logging.getLogger("dagpipe")

FIRST_FRAME = "first frame"
"""The digest a ``previous`` port has in a dataset's first frame (its value is None)."""

_PROVENANCE_PACKAGES = ("dagpipe", "numpy", "scipy", "zarr", "pydantic", "opencv-python-headless", "scikit-image")


@lru_cache(maxsize=1)
def library_versions() -> dict[str, str]:
    versions = {"python": platform.python_version()}
    for name in _PROVENANCE_PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            continue
    return versions


Status = Literal["running", "ran", "cached", "would run", "would run?"]
"""A node's state: ``running`` while its stage computes; then ``ran`` (this run computed it) or
``cached`` (its entry was there, or another frame computed it); ``plan`` reports ``would run``,
and ``would run?`` below a node that would run (its key depends on that output)."""


@dataclass
class NodeReport:
    """What happened (or would happen) to one node."""

    id: str
    stage: str
    status: Status
    seconds: float = 0.0
    key: str | None = None
    reason: str = ""
    warnings: tuple[str, ...] = ()  # what the stage warned of when it computed this output
    # where the seconds went: "key" (hashing, lookup), "load" (reading inputs), "compute" (the stage), "store"
    timings: dict[str, float] = field(default_factory=dict)

    def add(self, part: str, seconds: float) -> None:
        self.timings[part] = self.timings.get(part, 0.0) + seconds

    def as_json(self) -> dict[str, Any]:
        record = {"id": self.id, "stage": self.stage, "status": self.status, "seconds": round(self.seconds, 6), "reason": self.reason}
        if self.warnings:
            record["warnings"] = list(self.warnings)
        if self.timings:
            record["timings"] = {k: round(v, 6) for k, v in self.timings.items()}
        return record


def explain(parts: KeyParts, record: Mapping[str, Any] | None, graph: Graph, node: Node) -> str:
    """Why a node must run, compared with its last run in this cache."""
    if record is None:
        return "never run in this cache"
    if record.get("key") == parts.key:
        return "its output is no longer in the cache"
    reasons = []
    if record.get("stage") != parts.stage:
        reasons.append(f"stage changed from '{record.get('stage')}' to '{parts.stage}'")
    elif record.get("code") != parts.code:
        reasons.append(f"code of stage '{parts.stage}' changed")
    old_config = record.get("config", {})
    for name in sorted(set(old_config) | set(parts.config)):
        if old_config.get(name) != parts.config.get(name) and name not in parts.files:
            reasons.append(f"config {name}: {quote(old_config.get(name))} -> {quote(parts.config.get(name))}")
    for name in sorted(set(record.get("files", {})) | set(parts.files)):
        if record.get("files", {}).get(name) != parts.files.get(name):
            reasons.append(f"file in '{name}' changed")
    for port in sorted(set(record.get("inputs", {})) | set(parts.inputs)):
        if record.get("inputs", {}).get(port) != parts.inputs.get(port):
            source, earlier = node.inputs.get(port), node.previous.get(port)
            where = f" (from '{source.node}')" if source else f" (from '{earlier.node}' of the previous frame)" if earlier else ""
            reasons.append(f"input '{port}' changed{where}")
    return "; ".join(reasons) or "key changed"


class RunResult:
    """The outcome of :func:`run`: per-node status and seconds, and the outputs."""

    def __init__(
        self,
        graph: Graph,
        reports: dict[str, NodeReport],
        execution: "Execution",
        out_dir: Path | None,
        exports: Iterable[str] = (),
        run_id: str | None = None,
    ) -> None:
        self.graph = graph
        self.reports = reports
        self.out_dir = out_dir
        self.exports = tuple(exports)  # the nodes whose outputs the run exported (or would have, without an out dir)
        self.run_id = run_id  # its record in the cache's runs (None: not kept, or not yet)
        self._execution = execution

    def outputs_json(self) -> dict[str, dict[str, str]]:
        """Each exported output by the name its files take: its node, port, cache key and content digest, which
        find it in the cache again (``dagpipe runs export``)."""
        found = {}
        for node_id in self.exports:
            info = self._execution.infos.get(node_id)
            if info is None:
                continue
            ports = self.graph.nodes[node_id].stage.outputs
            for port in ports:
                name = node_id if len(ports) == 1 else f"{node_id}_{port}"
                found[name] = {"node": node_id, "port": port, "key": info.key, "digest": info.digest(port)}
        return found

    @property
    def status(self) -> dict[str, str]:
        return {k: r.status for k, r in self.reports.items()}

    @property
    def execution(self) -> "Execution":
        """What the run knows of its nodes' entries (for the next frame of a dataset, see ``previous:``)."""
        return self._execution

    @property
    def seconds(self) -> dict[str, float]:
        return {k: r.seconds for k, r in self.reports.items()}

    @property
    def keys(self) -> dict[str, str | None]:
        return {k: r.key for k, r in self.reports.items()}

    @property
    def warnings(self) -> dict[str, tuple[str, ...]]:
        """The warnings of each node that has some (kept with its cache entry, so cached nodes have them too)."""
        return {k: r.warnings for k, r in self.reports.items() if r.warnings}

    def output(self, node_id: str, port: str | None = None) -> Any:
        """The value of a node's output (its only output when ``port`` is None)."""
        node = self.graph.nodes[node_id]
        if port is None:
            if len(node.stage.outputs) != 1:
                raise ValueError(f"node '{node_id}' has outputs {sorted(node.stage.outputs)}: name one")
            port = next(iter(node.stage.outputs))
        return self._execution.value(node_id, port)

    @property
    def metrics(self) -> Any:
        """The summary of the graph's metrics node (its ``metrics:`` key, by default the node called
        ``metrics``), or None when the graph has none or this run left it out."""
        if self.graph.metrics is None or self.graph.metrics not in self.reports:
            return None
        value = self.output(self.graph.metrics)
        summary = value.summary() if hasattr(value, "summary") else None
        return summary

    def as_json(self) -> dict[str, Any]:
        # each node's config and inputs beside its status: what `dagpipe diff` and the report compare
        records = node_records(self.graph)
        return {
            "graph": self.graph.name,
            "run_id": self.run_id,
            "stages": [{**r.as_json(), **records.get(r.id, {})} for r in self.reports.values()],
            "metrics": self.metrics,
            "out_dir": None if self.out_dir is None else str(self.out_dir),
        }

    def __repr__(self) -> str:
        ran = sum(1 for r in self.reports.values() if r.status == "ran")
        width = max((len(n) for n in self.reports), default=0)
        lines = [
            f"<RunResult '{self.graph.name}': {ran} ran, {len(self.reports) - ran} cached in {sum(self.seconds.values()):.2f} s"
            + (f", outputs in {self.out_dir}>" if self.out_dir is not None else ">")
        ]
        for r in self.reports.values():
            warned = f"  ({len(r.warnings)} warning{'s' * (len(r.warnings) != 1)})" if r.warnings else ""
            lines.append(f"  {r.id:<{width}}  {r.status:<6} {r.seconds:8.3f} s{warned}")
        return "\n".join(lines)

    def _repr_html_(self) -> str:

        rows = "".join(
            f"<tr><td><b>{escape(r.id)}</b></td><td>{escape(r.stage)}</td><td>{escape(r.status)}</td>"
            f"<td style='text-align:right'>{r.seconds:.3f} s</td><td>{escape('; '.join(r.warnings))}</td></tr>"
            for r in self.reports.values()
        )
        scalars = numeric(self.metrics)
        metrics = "".join(f"<tr><td>{escape(k)}</td><td style='text-align:right'>{v:.4g}</td></tr>" for k, v in scalars.items())
        return (
            f"<p><b>Run of '{escape(self.graph.name)}'</b></p>"
            f"<table><tr><th>node</th><th>stage</th><th>status</th><th>time</th><th>warnings</th></tr>{rows}</table>"
            + (f"<table><tr><th>metric</th><th>value</th></tr>{metrics}</table>" if metrics else "")
        )


class Execution:
    """What one run of one graph knows: its nodes' entries and keys, the values it holds in memory
    (until no node needs them), its reports, and the entries and records it wrote."""

    def __init__(self, graph: Graph, cache: Cache, needed: list[str], keep: set[str]) -> None:
        self.graph = graph
        self.cache = cache
        self.order = needed
        self.keep = keep
        self.infos: dict[str, EntryInfo] = {}
        self.parts: dict[str, KeyParts] = {}
        self.values: dict[tuple[str, str], Any] = {}
        self.reports: dict[str, NodeReport] = {}
        self.created: list[str] = []
        self.records: dict[str, dict[str, Any]] = {}
        self.remaining = {n: 0 for n in needed}
        # the previous frame's run, for the nodes wired to its outputs (None: the first frame, or no dataset)
        self.previous: Execution | None = None
        self._previous_released = False
        for name in needed:
            for ref in graph.nodes[name].inputs.values():
                self.remaining[ref.node] += 1

    def found(self, node: Node, info: EntryInfo) -> None:
        """Take the node's entry, and repeat what its stage warned of when it computed it."""
        self.infos[node.id] = info
        report = self.reports.get(node.id)
        warnings = tuple(info.provenance.get("warnings") or ())
        if report is not None:
            report.warnings = warnings
        for message in warnings:
            log.warning("%s: node '%s' (stage '%s'): %s", self.graph.name, node.id, node.stage.name, message)

    def release_previous(self) -> None:
        """This frame is done: let go of the frame before (a long sequence keeps no chain of runs in memory)."""
        self.previous, self._previous_released = None, True

    def _check_previous(self, node: Node) -> None:
        if node.previous and self._previous_released:
            raise DagpipeError(
                f"node '{node.id}' of a finished frame takes the previous frame's outputs, which this run no longer holds: "
                "run the dataset again to recompute it"
            )

    def key_for(self, node: Node) -> KeyParts:
        self._check_previous(node)
        check_resolved(node, self.graph.file)
        inputs = {port: self.infos[ref.node].digest(ref.output or "") for port, ref in node.inputs.items()}
        for port, ref in node.previous.items():
            inputs[port] = FIRST_FRAME if self.previous is None else self.previous.infos[ref.node].digest(ref.output or "")
        try:
            return key_parts(node.stage, node.config, inputs, self.cache.files, self.cache.code)
        except InputError as exc:
            raise node.locate(exc, self.graph.file) from None

    def _corrupt(self, node: Node, exc: CorruptEntry) -> None:
        log.warning(
            "cache entry %s of node '%s' (stage '%s') is corrupt: %s; discarded, recomputing",
            exc.key,
            node.id,
            node.stage.name,
            exc.reason,
        )
        self.cache.store.delete(exc.key)

    def value(self, node_id: str, port: str, loader: str | None = None) -> Any:
        """An output's value, loaded from the cache (the seconds counted to the node ``loader`` that needs it)."""
        if (node_id, port) in self.values:
            return self.values[(node_id, port)]
        node = self.graph.nodes[node_id]
        start = time.perf_counter()
        try:
            value = self.cache.store.load(self.infos[node_id], port)
            if loader in self.reports:
                self.reports[loader].add("load", time.perf_counter() - start)
        except CorruptEntry as exc:
            self._corrupt(node, exc)
            self.compute(node, self.parts[node_id], "its cache entry was corrupt")
            return self.values[(node_id, port)]
        self.values[(node_id, port)] = value
        return value

    def compute(self, node: Node, parts: KeyParts, reason: str) -> None:
        """Run the node's stage here, on its input values (from memory or the cache)."""
        inputs = self.inputs_of(node)()
        info, outputs, timings = compute_entry(
            self.cache.store, node, parts, inputs, graph_name=self.graph.name, graph_file=self.graph.file
        )
        self.completed(node, info, ran=True, timings=timings, outputs=outputs, reason=reason)

    def inputs_of(self, node: Node) -> Callable[[], dict[str, Any]]:
        """A function giving the node's input values, for computing it in this process."""

        def values() -> dict[str, Any]:
            self._check_previous(node)
            found = {port: self.value(ref.node, ref.output or "", loader=node.id) for port, ref in node.inputs.items()}
            if self.previous is not None:
                found.update({port: self.previous.value(ref.node, ref.output or "") for port, ref in node.previous.items()})
            return found

        return values

    def previous_ready(self, node: Node) -> bool:
        """Whether the outputs of the previous frame that ``node`` takes are in the cache."""
        return self.previous is None or all(ref.node in self.previous.infos for ref in node.previous.values())

    def completed(
        self,
        node: Node,
        info: EntryInfo,
        *,
        ran: bool,
        timings: Mapping[str, float] | None = None,
        outputs: Mapping[str, Any] | None = None,
        reason: str | None = None,
        seconds: float | None = None,
    ) -> None:
        """The node's entry is in the cache: ``ran`` if this run computed it (``outputs`` when it is
        in memory here, ``seconds`` of computing when it ran elsewhere)."""
        self.found(node, info)
        if info.created:
            self.created.append(info.key)
        for port, value in (outputs or {}).items():
            self.values[(node.id, port)] = value
        report = self.reports.get(node.id)
        if report is None:
            return
        report.status = "ran" if ran else "cached"
        if reason is not None:
            report.reason = reason
        if seconds is not None:
            report.seconds = seconds
        if ran:
            for part, spent in (timings or {}).items():
                report.add(part, spent)

    def release_inputs(self, node: Node) -> None:
        """The node is done with its inputs: drop the values no other node of the run needs."""
        for ref in node.inputs.values():
            self.remaining[ref.node] -= 1
            if self.remaining[ref.node] == 0 and ref.node not in self.keep:
                for k in [k for k in self.values if k[0] == ref.node]:
                    del self.values[k]

    def look_up(self, node: Node, parts: KeyParts, *, discard_corrupt: bool = True) -> tuple[EntryInfo | None, NodeReport]:
        """Look the node's key up and start its report; a corrupt entry is a miss, discarded unless
        ``discard_corrupt`` is false (a plan changes nothing)."""
        self.parts[node.id] = parts
        corrupt = None
        try:
            info = self.cache.store.lookup(parts.key)
        except CorruptEntry as exc:
            if discard_corrupt:
                self._corrupt(node, exc)
            info, corrupt = None, exc
        own = self.cache.history.last_run(self.graph.name, node.id, any_graph=False)
        if own is None or own.get("key") != parts.key:
            self.records[node.id] = parts.as_record()
        report = NodeReport(node.id, node.stage.name, "cached", key=parts.key)
        self.reports[node.id] = report
        if info is None:
            report.status = "running"
            report.reason = (
                f"its cache entry is corrupt ({corrupt.reason})"
                if corrupt is not None and not discard_corrupt
                else explain(parts, own or self.cache.history.last_run(self.graph.name, node.id), self.graph, node)
            )
        else:
            self.found(node, info)
        return info, report

    def commit(self) -> None:
        """Keep this run's records of what ran (for ``plan``) and remembered digests.

        A node still ``running`` (the run was interrupted while it computed)
        has no entry: it is not recorded, so the next run explains itself as
        this one would have.
        """
        self.cache.store.flush()  # records name entries: those a store writes behind the run are stored first
        running = {k for k, r in self.reports.items() if r.status == "running"}
        for node_id, record in self.records.items():
            if node_id not in running:
                self.cache.history.record_run(self.graph.name, node_id, record)
        self.records.clear()
        statuses = {k: r.status for k, r in self.reports.items() if k not in running}
        if self.cache.history.last_statuses(self.graph.name) != statuses:
            self.cache.history.record_statuses(self.graph.name, statuses)
        self.cache.flush_memos()

    def roll_back(self) -> None:
        """Undo this run's writes: a run stopped by bad input leaves the cache as it was.

        Except the states the next frame of a dataset takes (``previous:``):
        computed before the bad input was met, they are right, and the next
        frame may already be using them.
        """
        carried = {ref.node for node in self.graph.nodes.values() for ref in node.previous.values()}
        kept = {self.infos[n].key for n in carried if n in self.infos}
        for key in self.created:
            if key in kept:
                continue
            self.cache.store.delete(key)
        self.created.clear()
        self.records.clear()


def compute_entry(
    store: Store,
    node: Node,
    parts: KeyParts,
    inputs: Mapping[str, Any],
    *,
    graph_name: str,
    graph_file: str | None,
) -> tuple[EntryInfo, dict[str, Any], dict[str, float]]:
    """Run one node's stage on its input values and store the outputs under ``parts.key``.

    The one place a stage runs, in this process or on a worker; errors come
    out as :class:`InputError` (located at the node) or :class:`StageError`.
    Returns the entry, the outputs and the seconds of ``compute`` and ``store``.
    """
    arguments = {port: inputs.get(port) for port in node.stage.inputs}
    start = time.perf_counter()
    try:
        with _stage_warnings() as warned:
            outputs = node.stage(node.config, **arguments)
    except InputError as exc:
        raise node.locate(exc, graph_file) from None
    except DagpipeError:
        raise
    except Exception as exc:
        raise StageError(node.id, node.stage.name, exc, graph=node.file or graph_file) from exc
    seconds = time.perf_counter() - start
    provenance = {
        "stage": node.stage.name,
        "node": node.id,
        "graph": graph_name,
        "config": node.config_json,
        "inputs": dict(parts.inputs),
        "files": dict(parts.files),
        "code": parts.code,
        "versions": library_versions(),
        "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "seconds": seconds,
        "host": platform.node(),
        "warnings": warned,
    }
    start = time.perf_counter()
    info = store.save(parts.key, outputs, provenance)
    return info, outputs, {"compute": seconds, "store": time.perf_counter() - start}


class _Collector(logging.Handler):
    """What a stage logs at WARNING or above on any logger but dagpipe's, from its own thread or a
    thread started while it runs."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.thread = threading.get_ident()
        self.before = {t.ident for t in threading.enumerate()} - {self.thread}  # the process's threads already there
        self.messages: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        if record.thread not in self.before and record.name != "dagpipe" and not record.name.startswith("dagpipe."):
            self.messages.append(record.getMessage())


# The warnings filters and the recorder are the process's: one stage records at a time in a process.
# dagpipe's executors compute one stage at a time per process anyway (a Dask cluster it starts has
# one thread per worker); a worker of several threads computes its stages one after another.
_RECORDING = threading.RLock()  # re-entrant: a stage may run a graph of its own


def _recording_filters() -> None:
    """Inside ``catch_warnings``: the filters as they were, but every warning not ignored (or raised as an
    error) recorded each time it occurs ("always"), not once per place and process as "default" does:
    each stage computation warns as a first one would."""
    kept: list[Any] = list(warnings.filters)
    warnings.resetwarnings()
    for action, message, category, module, lineno in reversed(kept):
        # a filter holds its patterns compiled, or as the text given, or None for any
        warnings.filterwarnings(
            action if action in ("ignore", "error") else "always",
            message=getattr(message, "pattern", message) or "",
            category=category,
            module=getattr(module, "pattern", module) or "",
            lineno=lineno,
        )
    warnings.filterwarnings("always", append=True)


@contextmanager
def _stage_warnings() -> Iterator[list[str]]:
    """The warnings a stage gives while it runs: what it logs (on any logger but dagpipe's) and what it
    or a library raises with :func:`warnings.warn`, in its thread or in threads it starts.

    They are kept with the entry, so that a cached result repeats them,
    and reported located at the node instead of bare (a torch
    ``UserWarning`` does not reach stderr on its own).
    """
    messages: list[str] = []
    with _RECORDING, warnings.catch_warnings(record=True) as caught:
        _recording_filters()
        collector = _Collector()
        root = logging.getLogger()
        root.addHandler(collector)
        try:
            yield messages
        finally:
            root.removeHandler(collector)
            for text in [*collector.messages, *(f"{w.category.__name__}: {w.message}" for w in caught)]:
                if text not in messages:
                    messages.append(text)


def prepare(graph: Graph, targets: Iterable[str] | None) -> list[str]:

    frames = expand_frames(graph)
    if frames is not None:
        raise GraphError(
            Problem(
                f"the graph is a dataset of {len(frames)} frames: run it with 'dagpipe run' or "
                "dagpipe.execution.executors.run_frames(dagpipe.model.dataset.expand_frames(graph)), one graph per frame",
                file=graph.file,
            )
        )
    targets = list(targets) if targets is not None else None
    check_targets(graph, targets)
    order = graph.order(targets or None)
    _check_files(graph, order)
    return order


def check_targets(graph: Graph, targets: Iterable[str] | None) -> None:
    """Raise GraphError naming each target that is no node of ``graph``."""
    unknown = [t for t in targets or [] if t not in graph.nodes]
    if unknown:
        raise GraphError([Problem(f"unknown target node{did_you_mean(t, graph.nodes)}", file="--target", node=t) for t in unknown])


def check_files(graph: Graph) -> None:
    """Raise InputError when a config of ``graph`` names a file that is not there (what every run checks first)."""
    _check_files(graph, graph.order())


def _check_files(graph: Graph, order: list[str]) -> None:
    """Fail before anything runs when a config names a file that is not there."""
    for node_id in order:
        node = graph.nodes[node_id]
        for name in file_fields(type(node.config)):
            value = getattr(node.config, name)
            if value in (None, ""):
                continue
            try:
                os.stat(value)
            except FileNotFoundError:
                # A default that names a file came from the environment or the stage: say so, or the
                # user searches their graph files for a path none of them holds.
                origin = (
                    ""
                    if name in node.sources
                    else (f" (not set by a graph file or --set: the stage's default; {type(node.config).model_fields[name].description})")
                )
                raise InputError(
                    f"file not found{origin}", field=name, file=str(value), node=node_id, graph=node.source_of(name) or graph.file
                ) from None
            except OSError as exc:  # a name too long for the file system, a loop of links, no permission
                raise InputError(
                    f"cannot read it ({exc.strerror})", field=name, file=str(value), node=node_id, graph=node.source_of(name) or graph.file
                ) from None
            except ValueError:  # a NUL character, which no file name can hold
                raise InputError(
                    "not a file name: it holds a NUL character",
                    field=name,
                    file=str(value).replace("\0", "\\0"),
                    node=node_id,
                    graph=node.source_of(name) or graph.file,
                ) from None


def check_out_dir(out_dir: str | os.PathLike[str] | None, cache: Cache) -> None:
    """Refuse, before anything runs, an out directory outputs must not go to: ``/``, the cache or inside it."""
    if out_dir is None:
        return
    out = Path(out_dir).resolve()
    root = cache.root.resolve() if cache.root is not None else None
    if out == Path(out.anchor) or (root is not None and (out == root or root in out.parents)):
        raise InputError(
            "the out directory must not be the file system's root, the cache or a directory inside the cache; give another --out",
            field="out",
            file=str(out_dir),
        )
    if out.exists() and not out.is_dir():
        raise InputError("the out directory is a file; give a directory (it is created if missing)", field="out", file=str(out_dir))


def _intact(path: Path) -> bool:
    """A file an earlier export wrote is still there as itself (a link planted in its place is not)."""
    return path.is_file() and not path.is_symlink()


def export_outputs(
    out_dir: Path,
    outputs: Iterable[tuple[str, Callable[[], str], Callable[[], Any]]],
    summary: Callable[[], Mapping[str, Any]],
    index: dict[str, Any],
) -> None:
    """Export each output, given as (name, a function giving its digest, one giving its value), into ``out_dir``,
    with the index of what was exported and ``run.json`` (what ``summary`` gives), all or nothing. ``index`` is
    the last export's there (name: digest, type and files; empty for none): an output it shows with the same
    digest and its files intact is not written again.

    Digests, values and ``summary`` are asked for as the export goes: reading a value can recompute its node
    (a corrupt entry), and what is written after it (its digest in the index, ``run.json``) must say so.

    Everything is written into a staging directory and moved into
    ``out_dir`` only once all of it is written (:func:`dagpipe.fileio.staged`):
    a failing export leaves the out directory as it was, and a link planted
    there is replaced, never written through.
    """
    with staged(out_dir, last=(_EXPORT_INDEX, "run.json")) as stage:
        for name, digest_of, value_of in outputs:
            previous = index.get(name)
            if previous and previous["digest"] == digest_of() and all(_intact(out_dir / f) for f in previous["files"]):
                continue
            value = value_of()
            if value is None or not hasattr(value, "export"):
                continue
            files = value.export(stage, name)
            index[name] = {"digest": digest_of(), "type": value.type_name, "files": [os.path.relpath(f, stage) for f in files]}
        (stage / _EXPORT_INDEX).write_text(json.dumps(index, indent=1))
        (stage / "run.json").write_text(json.dumps(summary(), indent=1, allow_nan=True))


_EXPORT_INDEX = ".dagpipe-outputs.json"


def _write_outputs(execution: Execution, result: "RunResult", names: Iterable[str], out_dir: Path) -> None:
    """Export the outputs whose content changed since the last export here, and ``run.json``
    (:func:`export_outputs`); an OSError is said as an :class:`OutputError`."""
    graph = result.graph
    index_path = out_dir / _EXPORT_INDEX
    try:
        index = json.loads(index_path.read_text()) if index_path.is_file() and not index_path.is_symlink() else {}
    except (OSError, ValueError):
        index = {}
    outputs = [
        (
            node_id if len(graph.nodes[node_id].stage.outputs) == 1 else f"{node_id}_{port}",
            lambda node_id=node_id, port=port: execution.infos[node_id].digest(port),
            lambda node_id=node_id, port=port: execution.value(node_id, port),
        )
        for node_id in names
        for port in graph.nodes[node_id].stage.outputs
    ]
    with writing_outputs(out_dir, "write the outputs, the out directory is as it was"):
        export_outputs(out_dir, outputs, result.as_json, index)


@contextmanager
def writing_outputs(out_dir: Path, doing: str) -> Iterator[None]:
    """An OSError in the block said as an :class:`OutputError` ("cannot ``doing``: ..."); dagpipe's own errors
    (a cache that cannot be read, an output it no longer holds) are said already, and go on as they are."""
    try:
        yield
    except DagpipeError:
        raise
    except OSError as exc:
        where = f" ({exc.filename})" if exc.filename else ""
        raise OutputError(f"cannot {doing}: {exc.strerror or exc}{where}", path=str(out_dir)) from None


def finish(
    execution: Execution, graph: Graph, exports: list[str], out_dir: str | os.PathLike[str] | None, *, run_id: str | None = None
) -> RunResult:
    """Export a finished execution's outputs, write ``run.json`` and commit its records (after the outputs:
    a store writing behind the run may still be writing, :meth:`Execution.commit`; also when the export fails)."""
    out = None if out_dir is None else Path(out_dir)
    result = RunResult(graph, execution.reports, execution, out, exports, run_id)
    try:
        if out is not None:
            _write_outputs(execution, result, exports, out)
    except BaseException:
        try:
            execution.commit()
        except DagpipeError as exc:  # the failure said is the export's
            log.warning("the records of this run could not be kept either: %s", exc)
        raise
    try:
        execution.commit()
    except CacheError as exc:
        if out is None:
            raise
        raise CacheError(f"the outputs are written to {out}, but the cache could not store this run's entries: {exc}") from None
    return result
