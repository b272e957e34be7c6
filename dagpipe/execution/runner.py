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
from typing import Any, Iterable

from dagpipe.cache import Cache, open_cache
from dagpipe.cache.runs import new_run_id
from dagpipe.execution.compute import NodeReport, RunResult, Status, check_out_dir, explain
from dagpipe.execution.hooks import Hook, Hooks, RunStart, node_events
from dagpipe.execution.records import keep_record, record_of_run, recording, run_record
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
    hooks: Hook | Iterable[Hook] | None = None,
) -> RunResult:
    """Run ``graph`` through the cache; only nodes whose keys miss are computed.

    ``targets`` restricts the run to those nodes and what they need.
    ``out_dir`` (when given) receives the exported final outputs: the
    targets, or else the graph's ``outputs``. ``hooks`` hear the run's
    events (:mod:`dagpipe.execution.hooks`). The run's record is kept in
    the cache's runs, and ``RunResult.run_id`` names it.
    """
    cache = open_cache(cache)
    check_out_dir(out_dir, cache)
    started, clock = time.time(), time.perf_counter()
    run_id = new_run_id(started)
    frame = FrameProgress(Frame("", graph), cache, targets, None if cache.store.read_only else run_id)
    watch = Hooks.of(hooks)
    watch.run_started(RunStart(run_id, "run", graph.name, 1, len(frame.order)))

    def failed(error: str) -> dict[str, Any]:
        stages = [r.as_json() for r in frame.execution.reports.values()]
        return run_record(run_id, "run", graph.name, started, time.perf_counter() - clock, graph=graph, error=error, stages=stages)

    with recording(cache, failed, watch) as run_log:
        Scheduler(cache, InlineExecutor(cache), on_node=node_events(watch), out=None if out_dir is None else Path(out_dir)).run([frame])
    if frame.exception is not None:
        error = frame.exception
        keep_record(cache, lambda: failed(str(error)), run_log, watch)
        raise error
    assert frame.outcome is not None and frame.outcome.result is not None
    result = frame.outcome.result
    seconds = time.perf_counter() - clock
    result.run_id = keep_record(
        cache, lambda: run_record(run_id, "run", graph.name, started, seconds, graph=graph, **record_of_run(result)), run_log, watch
    )
    return result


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
