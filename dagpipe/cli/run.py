"""The commands on one graph: ``run`` (frames, executors and live mode included), ``plan`` and ``show``."""

from __future__ import annotations

import argparse
import math
import signal
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from dagpipe.cli._common import (
    cache_options,
    debug_option,
    emit_json,
    err,
    executor_options,
    hook_option,
    json_option,
    load,
    out_root,
    override_options,
    parent,
    plugin_hooks,
    quiet_option,
    skip_option,
    strict,
    tls_files,
    write_output,
)
from dagpipe.cli.progress import FrameLines, LivePrinter, NodeLines
from dagpipe.errors import InputError
from dagpipe.fileio import safe_component

if TYPE_CHECKING:
    from dagpipe.model.dataset import Frame
    from dagpipe.model.graph import Graph


def add_commands(sub: Any) -> None:
    graph_command = parent(
        lambda p: p.add_argument("graph", help="graph file (YAML)"),
        override_options(),
        skip_option,
        lambda p: p.add_argument("--target", action="append", metavar="NODE", help="run only what NODE needs (repeatable)"),
        cache_options(),
        json_option,
        debug_option,
    )

    def command(name: str, help_text: str, *more: argparse.ArgumentParser) -> argparse.ArgumentParser:
        parser: argparse.ArgumentParser = sub.add_parser(name, help=help_text, description=help_text, parents=[graph_command, *more])
        return parser

    p = command(
        "run", "Run a graph; only stages whose inputs, config or code changed run.", parent(quiet_option, executor_options, hook_option)
    )
    p.add_argument("--out", metavar="DIR", help="where final outputs go (default: $DAGPIPE_OUT or out, then /<graph name>)")
    p.add_argument("--strict", action="store_true", help="exit 2 when a stage warned (a suspicious input), after writing the outputs")
    p.add_argument(
        "--follow",
        metavar="DIR",
        help="live: run the frames written into DIR as they arrive, each after the one before, printing each frame's "
        "headline; Ctrl-C stops, the same command resumes",
    )
    p.add_argument("--poll", type=float, default=0.5, metavar="S", help="--follow: seconds between looks at DIR (default 0.5)")
    p.add_argument(
        "--settle",
        type=float,
        default=1.0,
        metavar="S",
        help="--follow: seconds a frame's files must stand still before it runs, so that no file is read while it is "
        "written (default 1); 0 for a camera that moves each finished file into place (a rename)",
    )
    p.set_defaults(func=cmd_run)
    command("plan", "Show which stages would run and why, without running anything.").set_defaults(func=cmd_plan)
    p = command("show", "Draw the DAG, coloured by status (ran in the last run, cached, would run).")
    p.add_argument(
        "--format",
        choices=["png", "mermaid", "dot"],
        default="png",
        help="png: a drawing (default ./graph.png); mermaid, dot: text on stdout (or -o FILE)",
    )
    p.add_argument("-o", "--output", metavar="FILE", help="where the drawing or text goes")
    p.set_defaults(func=cmd_show)


def cmd_run(args: argparse.Namespace) -> int:
    from dagpipe.execution.runner import run  # lazy, for start-up: pydantic, numpy
    from dagpipe.model.dataset import Frame, expand_frames  # lazy, for start-up: pydantic, numpy

    graph = load(args)
    out_dir = Path(args.out) if args.out else out_root() / safe_component(graph.name)
    if args.follow is not None:
        return _follow(args, graph, out_dir)
    frames = expand_frames(graph)
    if frames is not None or args.executor != "local":
        return _run_frames(args, graph, frames or [Frame("", graph)], out_dir)
    start = time.perf_counter()
    hooks = [*([] if args.quiet else [NodeLines()]), *plugin_hooks(args)]
    result = run(graph, cache=args.cache, targets=args.target, out_dir=out_dir, hooks=hooks)
    ran = sum(1 for s in result.status.values() if s == "ran")
    if not args.quiet:
        err(f"{graph.name}: {ran} ran, {len(result.status) - ran} cached in {time.perf_counter() - start:.2f} s; outputs in {out_dir}")
    if args.json:
        emit_json(result.as_json())
    return strict(args, sum(len(w) for w in result.warnings.values()))


def _follow(args: argparse.Namespace, graph: Graph, out_dir: Path) -> int:
    """Run the frames of a folder as they arrive (:mod:`dagpipe.execution.follow`) until Ctrl-C; a rerun resumes."""
    from dagpipe.execution.follow import Follower  # lazy, for start-up: pydantic, numpy

    if args.executor != "local":
        raise InputError("--follow runs each frame here as it arrives (--executor local)", field="executor", file="--follow")
    for field, value, least in (("poll", args.poll, 1e-3), ("settle", args.settle, 0.0)):
        if not (math.isfinite(value) and value >= least):
            raise InputError(f"--{field} {value:g}: give a finite number of seconds, at least {least:g}", field=field, file="--follow")
    hooks = [LivePrinter(args.quiet, str(args.follow)), *plugin_hooks(args)]
    follower = Follower(graph, str(args.follow), args.cache, out_dir, targets=args.target, settle_s=args.settle, hooks=hooks)
    if not args.quiet:
        err(f"{graph.name}: following {args.follow} every {args.poll:g} s (Ctrl-C stops; the same command resumes)")

    def stop(signum: int, frame: Any) -> None:  # a service manager's SIGTERM stops the run as Ctrl-C does
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, stop)
    try:
        while True:
            follower.look()  # what it sees is told to the hooks: the live printer says it
            time.sleep(args.poll)
    except KeyboardInterrupt:
        pass
    finally:
        follower.close()
    done = len(follower.records)
    if not args.quiet:
        err(f"stopped: {done} frame{'s' * (done != 1)} done, outputs in {out_dir}; the same command goes on from here")
    if follower.failing is not None:
        err(f"error: stopped while frame '{follower.failing}' fails (see above)")
        return 1
    return strict(args, follower.warnings)


def _run_frames(args: argparse.Namespace, graph: Graph, frames: list[Frame], out_dir: Path) -> int:
    from dagpipe.execution.executors import run_frames  # lazy, for start-up: pydantic, numpy

    if not args.quiet:
        workers = f", {args.workers} workers" if args.workers else ""
        err(f"{graph.name}: {len(frames)} frame{'s' * (len(frames) != 1)}, executor {args.executor}{workers}")
    tls = tls_files(args)
    result = run_frames(
        frames,
        args.cache,
        executor=args.executor,
        workers=args.workers,
        scheduler=args.scheduler,
        targets=args.target,
        out_dir=out_dir,
        hooks=[*([] if args.quiet else [FrameLines(bar=not args.json)]), *plugin_hooks(args)],
        tls=tls,
    )
    summary = result.as_json()
    text, aggregate_text = result.tables()
    result.write(out_dir)
    if args.json:
        emit_json(summary)
    elif not args.quiet:
        err(text)
        if len(frames) > 1:
            err("")
            err(aggregate_text)
    for frame in result.frames:
        if not frame.ok:
            err(f"error: {frame.error}")
    if not args.quiet:
        failed = sum(not f.ok for f in result.frames)
        err(f"{graph.name}: {len(frames) - failed}/{len(frames)} frames done in {result.seconds:.2f} s; outputs in {out_dir}")
        timing = result.timing
        if timing["median_latency_s"] is not None:
            rate = f", {timing['frames_per_s']:.2f} frames/s" if timing["frames_per_s"] else ""
            err(
                f"latency: the first frame {timing['first_latency_s']:.2f} s (imports, compilation); the {len(frames) - failed - 1} "
                f"after it {timing['median_latency_s']:.2f} s median, {timing['max_latency_s']:.2f} s at most{rate}"
                + (" (the failed frames left out)" if failed else "")
            )
    warned = sum(len(w) for f in result.frames if f.result is not None for w in f.result.warnings.values())
    return result.exit_code or strict(args, warned)


def cmd_plan(args: argparse.Namespace) -> int:
    from dagpipe.execution.runner import plan, plan_frames  # lazy, for start-up: pydantic, numpy
    from dagpipe.model.dataset import expand_frames

    graph = load(args)
    frames = expand_frames(graph)
    planned = plan_frames(frames or [], cache=args.cache, targets=args.target)
    if frames is None:
        planned = [("", plan(graph, cache=args.cache, targets=args.target))]
    if args.json:
        stages = [{"name": name, "stages": [r.as_json() for r in reports]} for name, reports in planned]
        emit_json({"graph": graph.name, "frames": stages} if frames is not None else {"graph": graph.name, "stages": stages[0]["stages"]})
        return 0
    for name, reports in planned:
        width = max((len(r.id) for r in reports), default=4)
        if name:
            print(f"frame {name}:")
        for r in reports:
            reason = f"  {r.reason}" if r.reason else ""
            print(f"{'  ' if name else ''}{r.id:<{width}}  {r.stage:<20} {r.status:<10}{reason}")
        would = sum(1 for r in reports if r.status != "cached")
        print(f"{graph.name}{f' frame {name}' if name else ''}: {would} would run, {len(reports) - would} cached")
    return 0


def cmd_show(args: argparse.Namespace) -> int:
    from dagpipe.cache import open_cache  # lazy, for start-up: pydantic, numpy
    from dagpipe.execution.runner import plan
    from dagpipe.model.dataset import expand_frames
    from dagpipe.presentation.show import draw, render_text

    graph = load(args)
    frames = expand_frames(graph)
    if frames is not None:  # every frame has the same DAG: show the first one's statuses
        graph = frames[0].graph
    cache = open_cache(args.cache)
    last = cache.history.last_statuses(graph.name)
    status = {}
    for report in plan(graph, cache=cache):
        # a node the cache can serve is shown as it went in the last run of this graph
        status[report.id] = last.get(report.id, "cached") if report.status == "cached" else report.status
    if args.json:
        described = graph.as_json()
        for node in described["nodes"]:
            node["status"] = status.get(node["id"])
        emit_json(described)
        return 0
    if args.format == "png":
        path = write_output(Path(args.output or "graph.png"), draw(graph, status), "--output")
        err(f"wrote {path}")
        return 0
    text = render_text(graph, status, args.format)
    if args.output:
        err(f"wrote {write_output(Path(args.output), text, '--output')}")
    else:
        sys.stdout.write(text)
    return 0
