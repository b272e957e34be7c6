"""Running a graph through the cache, and planning a run without running it.

Nodes run in topological order; a node whose key is in the cache is not
run, and its outputs are read only if a node that does run needs them (or
they are exported). A stored entry that fails verification is reported,
discarded and recomputed.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Callable, Iterable

from dagpipe.cache import Cache, open_cache
from dagpipe.errors import CorruptEntry
from dagpipe.execution.compute import Execution, NodeReport, Reporter, RunResult, Status, check_out_dir, explain, prepare
from dagpipe.execution.scheduler import FrameRun, InlineExecutor, Scheduler
from dagpipe.model.dataset import Frame
from dagpipe.model.graph import Graph

__all__ = ["run", "plan", "plan_frames", "RunResult", "NodeReport", "Status", "explain"]


def run(
    graph: Graph,
    cache: str | os.PathLike[str] | Cache | None = None,
    targets: Iterable[str] | None = None,
    *,
    out_dir: str | os.PathLike[str] | None = None,
    reporter: Reporter | None = None,
) -> RunResult:
    """Run ``graph`` through the cache; only nodes whose keys miss are computed.

    ``targets`` restricts the run to those nodes and what they need.
    ``out_dir`` (when given) receives the exported final outputs: the
    targets, or else the graph's ``outputs``.
    """
    cache = open_cache(cache)
    check_out_dir(out_dir, cache)
    frame = FrameRun(Frame("", graph), cache, targets)
    Scheduler(cache, InlineExecutor(cache), on_node=_reporting(reporter), out=None if out_dir is None else Path(out_dir)).run([frame])
    if frame.exception is not None:
        raise frame.exception
    assert frame.outcome is not None and frame.outcome.result is not None
    return frame.outcome.result


def _reporting(reporter: Reporter | None) -> Callable[[Any, NodeReport], None] | None:
    if reporter is None:
        return None
    return lambda frame, report: reporter(report, frame.index[report.id], len(frame.order))


def plan(
    graph: Graph,
    cache: str | os.PathLike[str] | Cache | None = None,
    targets: Iterable[str] | None = None,
) -> list[NodeReport]:
    """Which nodes a run would compute and why, without running anything.

    A node downstream of one that would run cannot know its key yet (the
    upstream output may come out bit-identical); it is reported as
    ``would run?`` with the upstream node named.
    """
    return _plan(graph, open_cache(cache), targets, None, set())[0]


def plan_frames(
    frames: Iterable[Any], cache: str | os.PathLike[str] | Cache | None = None, targets: Iterable[str] | None = None
) -> list[tuple[str, list[NodeReport]]]:
    """:func:`plan` for each frame of a dataset (:class:`dagpipe.model.dataset.Frame`), in order: a node
    wired to the previous frame is keyed by that frame's entry, or is ``would run?`` when it would run."""
    cache = open_cache(cache)
    planned = []
    previous: tuple[Execution | None, set[str]] = (None, set())
    for frame in frames:
        reports, execution, pending = _plan(frame.graph, cache, targets, *previous)
        planned.append((frame.name, reports))
        previous = (execution, pending)
    return planned


def _plan(
    graph: Graph, cache: Cache, targets: Iterable[str] | None, before: Execution | None, before_pending: set[str]
) -> tuple[list[NodeReport], Execution, set[str]]:
    order = prepare(graph, targets)
    execution = Execution(graph, cache, order, keep=set())
    execution.previous = before
    reports = []
    pending: set[str] = set()
    for node_id in order:
        node = graph.nodes[node_id]
        unknown = [ref.node for ref in node.inputs.values() if ref.node in pending]
        earlier = [ref.node for ref in node.previous.values() if ref.node in before_pending] if before is not None else []
        if unknown or earlier:
            pending.add(node_id)
            reason = (
                f"depends on '{unknown[0]}', which would run"
                if unknown
                else f"depends on '{earlier[0]}' of the previous frame, which would run"
            )
            reports.append(NodeReport(node_id, node.stage.name, "would run?", reason=reason))
            continue
        parts = execution.key_for(node)
        try:
            info = cache.store.lookup(parts.key)
        except CorruptEntry as exc:
            info = None
            reason = f"its cache entry is corrupt ({exc.reason})"
        else:
            reason = explain(parts, cache.history.last_run(graph.name, node_id), graph, node)
        if info is None:
            pending.add(node_id)
            reports.append(NodeReport(node_id, node.stage.name, "would run", key=parts.key, reason=reason))
        else:
            execution.infos[node_id] = info
            reports.append(NodeReport(node_id, node.stage.name, "cached", key=parts.key))
    return reports, execution, pending
