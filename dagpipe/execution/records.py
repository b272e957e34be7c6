"""What a run's record holds, and keeping it (the records themselves: :mod:`dagpipe.cache.runs`).

Every run through the library, and so every command that runs, ends with a
record: its id, start time and seconds, what kind of run it was (one graph,
the frames of a dataset, an ablation, a tuning), the graph's resolved
configs and inputs and the fields the command line set, the git commit of
the code (and whether it had uncommitted changes) for the repositories
holding the graph file and dagpipe, the library versions, each stage's
status, seconds, cache key and warnings, the metrics, where the outputs
went, and each exported output's cache key and digest, which find it again
after later runs have replaced the out directory. The run's log (what it
said at INFO and above) is kept beside it. A failed run is recorded too,
with its error.
"""

from __future__ import annotations

import functools
import logging
import platform
import socket
import subprocess
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Mapping

from dagpipe.cache import Cache
from dagpipe.errors import CacheError, DagpipeError, InputError, OutputError
from dagpipe.execution.compute import RunResult, check_out_dir, export_outputs, library_versions, writing_outputs
from dagpipe.execution.hooks import Hook
from dagpipe.fileio import safe_component
from dagpipe.model.edits import COMMAND_LINE
from dagpipe.model.graph import Graph, node_records
from dagpipe.model.registry import registry
from dagpipe.model.units import declared_changes

__all__ = [
    "RunLog",
    "code_state",
    "command_line_fields",
    "export_run",
    "failure_text",
    "keep_record",
    "record_of_run",
    "recording",
    "run_record",
]

log = logging.getLogger("dagpipe")

_PACKAGE = Path(__file__).resolve().parents[1]


def _git(folder: Path, *args: str) -> str | None:
    try:
        proc = subprocess.run(["git", *args], cwd=folder, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):  # no git here, or a hung one
        return None
    return proc.stdout if proc.returncode == 0 else None


@functools.lru_cache(maxsize=64)
def _repository(folder: Path) -> str | None:
    """The top folder of the git repository holding ``folder`` (None: none); a repository does not move
    while a process runs."""
    top = _git(folder, "rev-parse", "--show-toplevel")
    return top.strip() if top else None


def code_state(paths: Iterable[str | Path | None]) -> list[dict[str, Any]]:
    """The git repositories holding ``paths`` and dagpipe itself: each one's top folder, commit and whether its
    tracked files have changes not committed (``dirty``). A path in no repository adds nothing. One ``git
    status`` per repository and run: the commit and the changes are read anew every run, as they change."""
    found: dict[str, dict[str, Any]] = {}
    for path in [*paths, _PACKAGE]:
        if path is None:
            continue
        folder = Path(path).resolve()
        top = _repository(folder if folder.is_dir() else folder.parent)
        if top is None or top in found:
            continue
        status = _git(Path(top), "status", "--porcelain=v2", "--branch", "--untracked-files=no")
        lines = [] if status is None else status.splitlines()
        commit = next((line.split()[2] for line in lines if line.startswith("# branch.oid ")), None)
        found[top] = {
            "repository": top,
            "commit": None if commit in (None, "(initial)") else commit,
            "dirty": None if status is None else any(not line.startswith("#") for line in lines),
        }
    return list(found.values())


def command_line_fields(graph: Graph) -> dict[str, Any]:
    """The config fields the command line (or a caller's ``overrides``) set, as ``node.field: value``, each
    value as it was written (a pixel field before its conversion to the frame's size: ``nodes`` holds the
    value the stage got)."""
    found = {}
    for node_id, node in graph.nodes.items():
        written = {**node.config_json, **declared_changes(node)}
        for name, source in sorted(node.sources.items()):
            if source == COMMAND_LINE:
                found[f"{node_id}.{name}"] = written.get(name)
    return found


def run_record(
    run_id: str,
    kind: str,
    name: str,
    started: float,
    seconds: float,
    *,
    graph: Graph | None = None,
    files: Iterable[str] = (),
    error: str | None = None,
    **body: Any,
) -> dict[str, Any]:
    """A record of ``kind`` (``run``, ``frames``, ``ablation``, ``tuning``) named ``name``; ``graph`` the graph
    it ran (its nodes' configs, the fields set), ``files`` the spec or graph files whose repositories' code
    state it records besides the graph's; ``body`` the kind's own parts (a run's stages and outputs, a
    dataset's frames, an ablation's variants, a tuning's trials)."""
    files = [*([graph.file] if graph is not None and graph.file else []), *files]
    record: dict[str, Any] = {
        "id": run_id,
        "kind": kind,
        "graph": name,
        "graph_file": graph.file if graph is not None else None,
        "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(started)),
        "seconds": round(seconds, 3),
        "status": "failed" if error else "ok",
        "error": error,
        "host": socket.gethostname(),
        "python": platform.python_version(),
        "versions": library_versions(),
        "code": code_state(files),
    }
    if graph is not None:
        record["set"] = command_line_fields(graph)
        record["nodes"] = node_records(graph)
    record.update(body)
    return record


def record_of_run(result: RunResult) -> dict[str, Any]:
    """The parts of a record that one graph's run has: its stages (with their keys), metrics, out directory
    and exported outputs."""
    summary = result.as_json()
    keys = result.keys
    for stage in summary["stages"]:
        stage["key"] = keys.get(stage["id"])
    return {"stages": summary["stages"], "metrics": summary["metrics"], "out_dir": summary["out_dir"], "outputs": result.outputs_json()}


def keep_record(cache: Cache, make: Callable[[], Mapping[str, Any]], run_log: "RunLog", hooks: Hook | None = None) -> str | None:
    """Make the run's record (``make``), keep it with the run's log in the cache's records (a cache opened
    read-only keeps none), then tell ``hooks`` the run ended. Nothing here fails the run it records: a record
    that cannot be made or kept is said, never raised; the hooks then hear what could be made of it."""
    try:
        record: Mapping[str, Any] = make()
    except Exception as exc:  # noqa: BLE001  (a run's outputs stand whatever its record's trouble)
        log.warning("this run's record could not be made: %s: %s", type(exc).__name__, exc)
        return None
    kept = None
    if not cache.store.read_only:
        try:
            kept = cache.runs.add(record, run_log.text())
        except Exception as exc:  # noqa: BLE001  (as above: a full disk, a value JSON cannot hold)
            log.warning("this run's record could not be kept (its outputs are written): %s: %s", type(exc).__name__, exc)
    if hooks is not None:
        hooks.run_finished(record)
    return kept


def failure_text(exc: BaseException) -> str:
    """What a record says of the exception that ended its run."""
    if isinstance(exc, KeyboardInterrupt):
        return "interrupted"
    return str(exc) if isinstance(exc, DagpipeError) else f"{type(exc).__name__}: {exc}"


class RunLog(logging.Handler):
    """What the ``dagpipe`` logger passes during a run, at INFO and above, one line per message. The command
    line sets that logger to INFO; from Python it passes what the caller's logging lets through (WARNING by
    default). Two runs at once in threads of one process each keep the other's lines too."""

    def __init__(self) -> None:
        super().__init__(logging.INFO)
        self.lines: list[str] = []
        self.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))

    def emit(self, record: logging.LogRecord) -> None:
        try:
            self.lines.append(self.format(record))
        except Exception:  # noqa: BLE001  (a message that cannot be formatted is the logging module's to report)
            self.handleError(record)

    def text(self) -> str:
        return "\n".join(self.lines) + ("\n" if self.lines else "")


@contextmanager
def recording(cache: Cache, failed: Callable[[str], Mapping[str, Any]] | None, hooks: Hook | None = None) -> Iterator[RunLog]:
    """A :class:`RunLog` attached to the ``dagpipe`` logger for the block. A block that raises (a fault, a
    refused input, Ctrl-C) first keeps the record ``failed`` makes of its :func:`failure_text`
    (:func:`keep_record`, which tells ``hooks`` the run ended), then the error goes on: a run that did not end
    well is recorded too. ``failed`` None keeps none (a caller that records the run itself). The block's
    success is the caller's to record, with the log yielded."""
    handler = RunLog()
    logger = logging.getLogger("dagpipe")
    logger.addHandler(handler)
    try:
        yield handler
    except BaseException as exc:
        if failed is not None:
            error = failure_text(exc)
            keep_record(cache, lambda: failed(error), handler, hooks)
        raise
    finally:
        logger.removeHandler(handler)


def _runs_of(record: Mapping[str, Any]) -> list[tuple[str, Mapping[str, Any]]]:
    """The graph runs a record holds, each with the folder its outputs take below the export's: a run its own,
    a dataset's frames and an ablation's variants one folder each."""
    if record.get("kind") == "run":
        return [("", record)]
    parts = record.get("frames") or record.get("variants") or []
    return [(safe_component(str(p["name"])), p) for p in parts]


def export_run(cache: Cache, record: Mapping[str, Any], out_dir: Path) -> list[Path]:
    """Write the outputs of the run ``record`` describes into ``out_dir`` again, from the cache's entries (each
    found by the key the record kept), with a ``run.json`` per graph run; returns the folders written.

    Raises :class:`InputError` for a record that holds no outputs (a tuning, a failed run) and :class:`CacheError`
    for an output whose entry the cache no longer holds (removed by ``cache gc``), naming it."""
    registry()  # the stage packages define the outputs' types, which reading them back needs
    runs = [(folder, run) for folder, run in _runs_of(record) if run.get("outputs")]
    if not runs:
        raise InputError(f"run {record['id']} ({record.get('kind')}, {record.get('status')}) kept no outputs to export", field="run")
    check_out_dir(out_dir, cache)
    if out_dir.exists() and not out_dir.is_dir():
        raise OutputError("not a folder: the outputs of a run go into a folder", path=str(out_dir))
    with writing_outputs(out_dir, "write the run's outputs"):
        return [_export_one(cache, record, folder, run, out_dir) for folder, run in runs]


def _export_one(cache: Cache, record: Mapping[str, Any], folder: str, run: Mapping[str, Any], out_dir: Path) -> Path:
    """One graph run's outputs and ``run.json`` into ``out_dir/folder``, all or nothing."""
    target = out_dir / folder if folder else out_dir

    def kept(name: str, where: Mapping[str, Any]) -> Any:
        info = cache.store.lookup(where["key"])
        if info is None or info.digest(where["port"]) != where["digest"]:
            raise CacheError(
                f"run {record['id']}: output '{name}' (node '{where['node']}') is no longer in the cache "
                f"(entry {where['key'][:16]}...); run the graph again to make it",
                path=str(cache.root),
            )
        return cache.store.load(info, where["port"])

    outputs = [
        (name, lambda where=where: str(where["digest"]), lambda name=name, where=where: kept(name, where))
        for name, where in run["outputs"].items()
    ]
    summary = {
        "graph": record.get("graph") if not folder else f"{record.get('graph')}.{folder}",
        "run_id": record["id"],
        "stages": run.get("stages") or [],
        "metrics": run.get("metrics"),
        "out_dir": str(target),
    }
    export_outputs(target, outputs, lambda: summary, {})
    return target
