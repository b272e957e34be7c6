"""Running a graph through the cache, and planning a run without running it.

Nodes run in topological order; a node whose key is in the cache is not
run, and its outputs are read only if a node that does run needs them (or
they are exported). A stored entry that fails verification is reported,
discarded and recomputed.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any, Callable, Iterable

from dagpipe.cache import Cache, open_cache
from dagpipe.cache.runs import new_run_id
from dagpipe.execution.compute import NodeReport, Reporter, RunResult, Status, check_out_dir, explain
from dagpipe.execution.records import capturing, keep_record, record_of_run, run_record
from dagpipe.execution.scheduler import FrameProgress, InlineExecutor, PlanExecutor, Scheduler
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
    started, clock = time.time(), time.perf_counter()
    run_id = new_run_id(started)
    frame = FrameProgress(Frame("", graph), cache, targets, run_id)
    with capturing() as run_log:
        Scheduler(cache, InlineExecutor(cache), on_node=_reporting(reporter), out=None if out_dir is None else Path(out_dir)).run([frame])
    seconds = time.perf_counter() - clock
    if frame.exception is not None:
        stages = [r.as_json() for r in frame.execution.reports.values()]
        keep_record(
            cache, run_record(run_id, "run", graph.name, started, seconds, graph=graph, error=str(frame.exception), stages=stages), run_log
        )
        raise frame.exception
    assert frame.outcome is not None and frame.outcome.result is not None
    result = frame.outcome.result
    result.run_id = keep_record(
        cache, run_record(run_id, "run", graph.name, started, seconds, graph=graph, **record_of_run(result)), run_log
    )
    return result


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
    return plan_frames([Frame("", graph)], cache, targets)[0][1]


def plan_frames(
    frames: Iterable[Frame], cache: str | os.PathLike[str] | Cache | None = None, targets: Iterable[str] | None = None
) -> list[tuple[str, list[NodeReport]]]:
    """:func:`plan` for each frame of a dataset (:class:`dagpipe.model.dataset.Frame`), in order: a node
    wired to the previous frame is keyed by that frame's entry, or is ``would run?`` when it would run.

    The run's own loop (:class:`~dagpipe.execution.scheduler.Scheduler`) with an executor that computes
    nothing: a plan keys, looks up and explains exactly as a run would, and changes nothing (a corrupt
    entry is reported, not discarded; no record is kept). Its reports carry no times.
    """
    cache = open_cache(cache)
    progress = [FrameProgress(frame, cache, targets) for frame in frames]
    Scheduler(cache, PlanExecutor()).run(progress)
    planned = []
    for frame in progress:
        if frame.exception is not None:
            raise frame.exception
        reports = [frame.execution.reports[n] for n in frame.order if n in frame.execution.reports]
        for report in reports:
            report.seconds, report.timings = 0.0, {}
        planned.append((frame.frame.name, reports))
    return planned
