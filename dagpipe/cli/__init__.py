"""The ``dagpipe`` command: a thin layer over the library.

``main(argv) -> int`` parses arguments, calls the library and maps errors to
exit statuses in one place: 0 success, 2 invalid graph/config/override/input,
1 a failure while running. Human-readable output goes to stderr; ``--json``
puts exactly one JSON object on stdout, an error included
(``{"error": {"kind", "message", "file", "node", "field"}}``). Tracebacks
only with ``--debug``. Output piped into a reader that stops early (``head``)
ends the command quietly (status 141).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import re
import sys
import time
import traceback
from pathlib import Path
from typing import Any, Sequence

from dagpipe.errors import CacheError, DagpipeError, GraphError, InputError, OutputError, StageError

__all__ = ["main"]


def _emit_json(value: Any) -> None:
    sys.stdout.write(json.dumps(value, indent=1, allow_nan=True) + "\n")


def _err(text: str = "") -> None:
    sys.stderr.write(text + "\n")


def _out_root() -> Path:
    """Where outputs go without --out: ``$DAGPIPE_OUT`` or ``./out``."""
    return Path(os.environ.get("DAGPIPE_OUT") or "out")


def _overrides(args: argparse.Namespace) -> dict[str, Any]:
    from dagpipe.model.loader import parse_overrides

    return parse_overrides(args.set or [], args.stage or [])


def _load(args: argparse.Namespace):
    from dagpipe.model.loader import load_graph

    return load_graph(args.graph, _overrides(args)).without(getattr(args, "skip", None) or [])


def _progress(quiet: bool):
    if quiet:
        return None

    live = sys.stderr.isatty()

    def report(node_report, index: int, total: int) -> None:
        if node_report.status == "running":
            if live:  # a line that the finished line overwrites
                sys.stderr.write(f"[{index}/{total}] {node_report.id} ({node_report.stage}) running...\r")
                sys.stderr.flush()
            return
        reason = f"  ({node_report.reason})" if node_report.status == "ran" and node_report.reason else ""
        _err(
            ("\033[K" if live else "") + f"[{index:>{len(str(total))}}/{total}] {node_report.id:<20} {node_report.stage:<20} "
            f"{node_report.status:<7} {node_report.seconds:8.3f} s{reason}"
        )

    return report


def cmd_run(args: argparse.Namespace) -> int:
    from dagpipe.model.dataset import Frame, expand_frames
    from dagpipe.execution.runner import run
    from dagpipe.fileio import safe_component

    graph = _load(args)
    out_dir = Path(args.out) if args.out else _out_root() / safe_component(graph.name)
    if args.follow is not None:
        return _follow(args, graph, out_dir)
    frames = expand_frames(graph)
    if frames is not None or args.executor != "local":
        return _run_frames(args, graph, frames or [Frame("", graph)], out_dir)
    start = time.perf_counter()
    result = run(graph, cache=args.cache, targets=args.target, out_dir=out_dir, reporter=_progress(args.quiet))
    ran = sum(1 for s in result.status.values() if s == "ran")
    if not args.quiet:
        _err(f"{graph.name}: {ran} ran, {len(result.status) - ran} cached in {time.perf_counter() - start:.2f} s; outputs in {out_dir}")
    if args.json:
        _emit_json(result.as_json())
    return _strict(args, sum(len(w) for w in result.warnings.values()))


def _strict(args: argparse.Namespace, warnings: int) -> int:
    """With --strict, a run whose stages warned exits 2 (its outputs are written all the same)."""
    if args.strict and warnings:
        _err(f"error: --strict: the stages warned {warnings} time{'s' * (warnings != 1)} (see above); fix the inputs or drop --strict")
        return 2
    return 0


def _follow(args: argparse.Namespace, graph, out_dir: Path) -> int:
    """Run the frames of a folder as they arrive (:mod:`dagpipe.execution.follow`) until Ctrl-C; a rerun resumes."""
    import signal

    from dagpipe.errors import InputError
    from dagpipe.execution.follow import Follower

    if args.executor != "local":
        raise InputError("--follow runs each frame here as it arrives (--executor local)", field="executor", file="--follow")
    follower = Follower(graph, str(args.follow), args.cache, out_dir, targets=args.target)
    if not args.quiet:
        _err(f"{graph.name}: following {args.follow} every {args.poll:g} s (Ctrl-C stops; the same command resumes)")

    def stop(signum, frame):  # a service manager's SIGTERM stops the run as Ctrl-C does
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, stop)
    try:
        while True:
            for event in follower.look():
                if event.kind == "failed":
                    _err(f"error: {event.text} (tried again when its files change; the frames after it wait)")
                elif args.quiet:
                    continue
                elif event.kind == "done":
                    _err(f"frame {event.frame}: " + ("; ".join(event.lines) or "done"))
                elif event.kind == "cached":
                    _err(f"{event.text} already done (cached), up to frame {event.frame}")
                elif event.kind == "idle":
                    _err(f"still following {args.follow}: {event.text}")
                else:
                    _err(f"frame {event.frame} {event.text}")
            time.sleep(args.poll)
    except KeyboardInterrupt:
        follower.flush()
        done = len(follower.records)
        if not args.quiet:
            _err(f"stopped: {done} frame{'s' * (done != 1)} done, outputs in {out_dir}; the same command goes on from here")
        if follower.failing is not None:
            _err(f"error: stopped while frame '{follower.failing}' fails (see above)")
            return 1
        return _strict(args, follower.warnings)


def _run_frames(args: argparse.Namespace, graph, frames, out_dir: Path) -> int:
    from dagpipe.execution.executors import run_frames

    def started(dashboard: str | None) -> None:
        if dashboard and not args.quiet:
            _err(f"Dask dashboard: {dashboard}")

    if not args.quiet:
        workers = f", {args.workers} workers" if args.workers else ""
        _err(f"{graph.name}: {len(frames)} frame{'s' * (len(frames) != 1)}, executor {args.executor}{workers}")
    from dagpipe.execution.executors import TLSFiles

    tls = TLSFiles(args.tls_ca_file, args.tls_cert, args.tls_key) if args.tls_ca_file or args.tls_cert or args.tls_key else None
    result = run_frames(
        frames, args.cache, executor=args.executor, workers=args.workers, scheduler=args.scheduler,
        targets=args.target, out_dir=out_dir, progress=not args.quiet, on_start=started, tls=tls,
    )
    summary = result.as_json()
    text, aggregate_text = result.tables()
    result.write(out_dir)
    if args.json:
        _emit_json(summary)
    elif not args.quiet:
        _err(text)
        if len(frames) > 1:
            _err("")
            _err(aggregate_text)
    for frame in result.frames:
        if not frame.ok:
            _err(f"error: {frame.error}")
    if not args.quiet:
        failed = sum(not f.ok for f in result.frames)
        _err(f"{graph.name}: {len(frames) - failed}/{len(frames)} frames done in {result.seconds:.2f} s; outputs in {out_dir}")
    warned = sum(len(w) for f in result.frames if f.result is not None for w in f.result.warnings.values())
    return result.exit_code or _strict(args, warned)


def cmd_compare(args: argparse.Namespace) -> int:
    from dagpipe.model.loader import load_graph
    from dagpipe.execution.runner import run
    from dagpipe.tables import columns_of, render, scalars

    overrides = _overrides(args)
    graphs = [load_graph(path, overrides).without(args.skip or []) for path in args.graphs]  # validate all before running any
    rows = []
    for graph in graphs:
        result = run(graph, cache=args.cache, reporter=_progress(args.quiet))
        ran = sum(1 for s in result.status.values() if s == "ran")
        rows.append({"graph": graph.name, **scalars(result.metrics), "ran": ran, "cached": len(result.status) - ran})
    columns = args.columns.split(",") if args.columns else columns_of(rows)
    if "graph" not in columns:
        columns.insert(0, "graph")
    text, markdown = render(rows, columns)
    if args.markdown:
        _write_output(Path(args.markdown), markdown + "\n", "--markdown")
    if args.json:
        _emit_json({"rows": rows})
    else:
        print(text)
    return 0


def cmd_ablate(args: argparse.Namespace) -> int:
    from dagpipe.studies.ablate import expand, load_spec, run_ablation
    from dagpipe.model.registry import registry
    from dagpipe.cache import open_cache
    from dagpipe.fileio import safe_component

    spec = load_spec(args.spec)
    # every variant is valid, and every file it names is there, before anything runs
    variants = expand(spec, registry(), skip=args.skip or [], overrides=_overrides(args))
    if spec.statistics is not None:  # the pairs name variants there are, before hundreds of runs
        from dagpipe.studies.benchmark import check_pairs, scene_conditions

        check_pairs(spec.statistics, [v.name for v in variants], scene_conditions(spec.scenes))
    out = Path(args.out) if args.out else _out_root() / safe_component(spec.name)

    def progress(row: dict[str, Any]) -> None:
        if not args.quiet:
            _err(f"{row['name']}: {row['ran']} ran, {row['cached']} cached")

    # a benchmark exports each run's metrics only: its hundreds of runs would write gigabytes of maps and clouds
    result = run_ablation(variants, open_cache(args.cache), out, on_variant=progress, metrics_only=spec.statistics is not None)
    columns = args.columns.split(",") if args.columns else None
    result.write(out, columns)
    statistics = None
    if spec.statistics is not None:  # a benchmark: the paired statistics over its scenes
        from dagpipe.studies.benchmark import benchmark_statistics, scene_conditions, scene_seeds

        statistics = benchmark_statistics(result.rows, spec.statistics, scene_conditions(spec.scenes), scene_seeds(spec.scenes))
        statistics.write(out)
    if args.json:
        _emit_json({**result.as_json(), **({"statistics": statistics.as_json()} if statistics else {})})
    elif statistics is not None:
        print("\n\n".join(statistics.tables()))
        _err(f"the {len(result.rows)} runs: {out / 'ablation.md'}; the statistics: {out / 'statistics.md'}")
    else:
        print(result.table(columns)[0])
    return 0


def cmd_tune(args: argparse.Namespace) -> int:
    from dagpipe.fileio import safe_component
    from dagpipe.studies.tune import load_tune_spec, tune

    spec = load_tune_spec(args.spec)
    out = Path(args.out) if args.out else _out_root() / safe_component(spec.name)

    def progress(number: int, value: float, best: float) -> None:
        if not args.quiet:
            _err(f"trial {number}: {value:.6g} (best {best:.6g})")

    result = tune(spec, args.cache, out, trials=args.trials, on_trial=progress)
    if args.json:
        _emit_json(result.as_json())
    else:
        print(result.markdown())
    _err(f"wrote {out / 'tuning.md'}, {out / 'tuning.json'} and {result.graph_file}")
    return 0


def cmd_diff(args: argparse.Namespace) -> int:
    from dagpipe.studies.diff import diff, load_side

    overrides = _overrides(args)
    result = diff(load_side(args.a, args.cache, overrides), load_side(args.b, args.cache, overrides))
    if args.markdown:
        _write_output(Path(args.markdown), result.markdown() + "\n", "--markdown")
    if args.json:
        _emit_json(result.as_json())
    else:
        print(result.text())
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from dagpipe.presentation.report import write_report

    metrics = args.metrics.split(",") if args.metrics else None
    path = write_report(args.out_dir, args.output, metrics=metrics, title=args.title)
    _err(f"wrote {path}")
    return 0


def cmd_show(args: argparse.Namespace) -> int:
    from dagpipe.model.dataset import expand_frames
    from dagpipe.execution.runner import plan
    from dagpipe.cache import open_cache
    from dagpipe.presentation.show import draw, render_text

    graph = _load(args)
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
        _emit_json(described)
        return 0
    if args.format == "png":
        path = _write_output(Path(args.output or "graph.png"), draw(graph, status), "--output")
        _err(f"wrote {path}")
        return 0
    text = render_text(graph, status, args.format)
    if args.output:
        _err(f"wrote {_write_output(Path(args.output), text, '--output')}")
    else:
        sys.stdout.write(text)
    return 0


def _write_output(path: Path, data: bytes | str, option: str) -> Path:
    """A file named on the command line, written atomically (a link there is replaced, not written through)."""
    from dagpipe.fileio import write_atomic

    try:
        return write_atomic(path, data.encode("utf-8") if isinstance(data, str) else data)
    except OSError as exc:
        raise InputError(f"cannot write it ({exc.strerror or exc})", field=option, file=str(path)) from None


def cmd_plan(args: argparse.Namespace) -> int:
    from dagpipe.model.dataset import expand_frames
    from dagpipe.execution.runner import plan, plan_frames

    graph = _load(args)
    frames = expand_frames(graph)
    planned = plan_frames(frames or [], cache=args.cache, targets=args.target)
    if frames is None:
        planned = [("", plan(graph, cache=args.cache, targets=args.target))]
    if args.json:
        stages = [{"name": name, "stages": [r.as_json() for r in reports]} for name, reports in planned]
        _emit_json({"graph": graph.name, "frames": stages} if frames is not None else {"graph": graph.name, "stages": stages[0]["stages"]})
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


def cmd_validate(args: argparse.Namespace) -> int:
    from dagpipe.studies.ablate import expand, is_spec, load_spec
    from dagpipe.model.loader import load_graph
    from dagpipe.model.registry import registry
    from dagpipe.studies.tune import check_space, is_tune_spec, load_tune_spec

    overrides = _overrides(args)
    problems: list[Any] = []
    checked = []
    for path in args.graphs:
        try:
            if is_tune_spec(path):  # a tuning spec: its base with every end of every parameter
                spec = load_tune_spec(path)
                check_space(spec, registry())
                checked.append({"file": path, "kind": "tuning spec", "parameters": len(spec.space)})
                _err(f"{path}: ok (tuning spec, {len(spec.space)} parameters)")
                continue
            if is_spec(path):  # an ablation spec: every variant it expands into
                ablation = load_spec(path)
                variants = expand(ablation, registry(), overrides=overrides)
                if ablation.statistics is not None:
                    from dagpipe.studies.benchmark import check_pairs, scene_conditions

                    check_pairs(ablation.statistics, [v.name for v in variants], scene_conditions(ablation.scenes))
                checked.append({"file": path, "kind": "ablation spec", "variants": len(variants)})
                _err(f"{path}: ok (ablation spec, {len(variants)} variants)")
                continue
            graph = load_graph(path, overrides)
        except GraphError as exc:
            problems.extend(exc.problems)
            continue
        checked.append({"file": path, "kind": "graph", "nodes": len(graph.nodes)})
        _err(f"{path}: ok ({len(graph.nodes)} nodes)")
    if problems:
        raise GraphError(problems)
    if args.json:
        _emit_json({"valid": checked})
    return 0


def cmd_stages(args: argparse.Namespace) -> int:
    from dagpipe.presentation.describe import describe_stages

    described = describe_stages()
    if args.json:
        _emit_json({"stages": described})
        return 0
    for info in described:
        ins = ", ".join(f"{p['name']}: {p['type']}" for p in info["inputs"]) or "-"
        outs = ", ".join(f"{p['name']}: {p['type']}" for p in info["outputs"])
        print(f"{info['name']}  ({ins}) -> {outs}")
        if info["summary"]:
            print(f"    {info['summary']}")
        for f in info["config"]:
            bounds = f"  [{f['bounds']}]" if f["bounds"] else ""
            desc = f"  {f['description']}" if f["description"] else ""
            default = "(required)" if f["required"] else f"= {f['default']!r}"
            print(f"    {f['name']}: {f['type']} {default}{bounds}{desc}")
    return 0


def cmd_schema(args: argparse.Namespace) -> int:
    from dagpipe.presentation.describe import graph_schema

    _emit_json(graph_schema())
    return 0


_SIZE = re.compile(r"^\s*(\d+(?:\.\d+)?)\s*([kmgt]?)i?b?\s*$", re.I)
_AGE = re.compile(r"^\s*(\d+(?:\.\d+)?)\s*([smhdw]?)\s*$", re.I)


def _positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number of at least 1, got {text!r}")
    return value


def _parse_size(text: str) -> int:
    match = _SIZE.match(text)
    if not match:
        raise argparse.ArgumentTypeError(f"expected a size such as 500M or 10G, got {text!r}")
    return int(float(match.group(1)) * 1024 ** "bkmgt".index((match.group(2) or "b").lower()))


def _parse_age(text: str) -> float:
    match = _AGE.match(text)
    if not match:
        raise argparse.ArgumentTypeError(f"expected an age such as 12h or 7d, got {text!r}")
    unit = {"s": 1, "m": 60, "h": 3600, "d": 86400, "w": 604800}[(match.group(2) or "s").lower()]
    return float(match.group(1)) * unit


def _human(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} TiB"


def _sync(args: argparse.Namespace) -> int:
    """``cache push`` / ``cache pull``: copy the entries a graph needs (or all) between the local and remote caches."""
    from dagpipe.cache.objects import ObjectStore
    from dagpipe.cache import open_cache
    from dagpipe.model.registry import registry
    from dagpipe.execution.runner import plan
    from dagpipe.cache.layered import copy_entry

    remote_url = args.remote or os.environ.get("DAGPIPE_REMOTE")
    if not remote_url:
        raise InputError("push and pull need the remote cache: give --remote URL (or set DAGPIPE_REMOTE)", field="remote")
    registry()  # the stages' data types, to read the entries
    local = open_cache(args.cache)
    remote = ObjectStore(remote_url)
    source, target = (local.store, remote) if args.action == "push" else (remote, local.store)
    present = {e.key for e in target.entries()}  # what the target held before: a pull's plan copies as it goes
    if args.graph:
        from dagpipe.model.loader import load_graph

        keys = []
        for path in args.graph:
            graph = load_graph(path)
            # pull plans through the layered cache, so an entry found remotely makes its consumers' keys known
            planning = open_cache(args.cache, remote=remote_url) if args.action == "pull" else local
            keys += [r.key for r in plan(graph, planning, targets=args.target) if r.status == "cached" and r.key]
    else:
        keys = [e.key for e in source.entries() if not e.provenance.get("corrupt")]
    copied = skipped = 0
    for key in dict.fromkeys(keys):
        if key in present:
            skipped += 1
        elif target.lookup(key) is not None or copy_entry(source, target, key) is not None:
            copied += 1
    where = remote.url if args.action == "push" else str(local.root)
    if args.json:
        _emit_json({"action": args.action, "copied": copied, "present": skipped, "to": where})
    else:
        _err(f"{args.action}: {copied} entries copied to {where}, {skipped} already there")
    return 0


def cmd_cache(args: argparse.Namespace) -> int:
    from dagpipe.cache import open_store

    if args.action in ("push", "pull"):
        return _sync(args)

    store = open_store(args.cache)
    where = getattr(store, "url", None) or str(getattr(store, "root", ""))
    if args.action == "ls":
        rows: list[dict[str, Any]] = [
            {
                "key": e.key,
                "stage": e.provenance.get("stage"),
                "node": e.provenance.get("node"),
                "graph": e.provenance.get("graph"),
                "bytes": e.nbytes,
                "time": e.provenance.get("time"),
                "seconds": e.provenance.get("seconds"),
                "corrupt": bool(e.provenance.get("corrupt")),
            }
            for e in store.entries()
        ]
        if args.json:
            _emit_json({"cache": str(where), "entries": rows})
        else:
            for r in rows:
                state = "CORRUPT" if r["corrupt"] else f"{r['stage']} ({r['node']})"
                print(f"{r['key']}  {_human(r['bytes']):>10}  {r['time'] or '':<24}  {state}")
            _err(f"{len(rows)} entries in {where}")
    elif args.action == "du":
        per_stage: dict[str, list[int]] = {}
        for e in store.entries():
            bucket = per_stage.setdefault(str(e.provenance.get("stage", "?")), [0, 0])
            bucket[0] += 1
            bucket[1] += e.nbytes
        total = sum(b for _, b in per_stage.values())
        if args.json:
            _emit_json({"cache": str(where), "bytes": total, "stages": {k: {"entries": v[0], "bytes": v[1]} for k, v in per_stage.items()}})
        else:
            for name, (count, size) in sorted(per_stage.items(), key=lambda kv: -kv[1][1]):
                print(f"{name:<24} {count:>6} entries  {_human(size):>10}")
            print(f"{'total':<24} {sum(c for c, _ in per_stage.values()):>6} entries  {_human(total):>10}  ({where})")
    elif args.action == "verify":
        checked, bad = 0, []
        for e in list(store.entries()):
            checked += 1
            problem = store.verify(e.key)
            if problem is None:
                continue
            bad.append({"key": e.key, "node": e.provenance.get("node"), "stage": e.provenance.get("stage"), "problem": problem})
            if not args.keep:
                store.delete(e.key)
        if args.json:
            _emit_json({"checked": checked, "corrupt": bad, "discarded": not args.keep})
        else:
            for b in bad:
                owner = f"node '{b['node']}' (stage '{b['stage']}')" if b.get("node") else "its node unknown (metadata unreadable)"
                print(f"{b['key']}  {owner}: {b['problem']}" + ("" if args.keep else "; discarded"))
            print(f"checked {checked} entries: {len(bad)} corrupt")
        return 1 if bad else 0
    elif args.action == "gc":
        if args.max_age is None and args.max_size is None:
            raise DagpipeError("cache gc needs --max-age and/or --max-size (for example --max-age 30d --max-size 20G)")
        removed, freed = store.gc(max_age_s=args.max_age, max_bytes=args.max_size)
        if args.json:
            _emit_json({"removed": [e.key for e in removed], "bytes_freed": freed})
        else:
            print(f"removed {len(removed)} entries, freed {_human(freed)}")
    return 0


class _UsageError(Exception):
    """A command line argparse refuses; ``main`` reports it (exit 2), as JSON too under ``--json``."""

    def __init__(self, parser: argparse.ArgumentParser, message: str) -> None:
        super().__init__(message)
        self.parser = parser


class _Parser(argparse.ArgumentParser):
    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("allow_abbrev", False)  # --js is not --json: an option is spelled out
        super().__init__(*args, **kwargs)

    def error(self, message: str):  # noqa: D102 - argparse would print and exit here
        raise _UsageError(self, message)


def _parser() -> argparse.ArgumentParser:
    from dagpipe import __version__

    parser = _Parser(prog="dagpipe", description="Declarative, cached, composable graphs of typed stages.")
    parser.add_argument("--version", action="version", version=f"dagpipe {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def overrides(p: argparse.ArgumentParser, where: str = "") -> None:
        p.add_argument("--set", action="append", metavar="NODE.FIELD=VALUE", help=f"override a config field{where} (repeatable)")
        p.add_argument(
            "--stage", action="append", metavar="NODE=STAGE",
            help=f"give a node another stage{where}, its config afresh (repeatable; the same as --set NODE.stage=STAGE)",
        )

    def skips(p: argparse.ArgumentParser) -> None:
        p.add_argument("--skip", action="append", metavar="NODE", help="leave NODE and what needs it out of the run, e.g. figures (repeatable)")

    def graph_command(name: str, help_text: str) -> argparse.ArgumentParser:
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.add_argument("graph", help="graph file (YAML)")
        overrides(p)
        skips(p)
        p.add_argument("--target", action="append", metavar="NODE", help="run only what NODE needs (repeatable)")
        p.add_argument("--cache", metavar="DIR", help="cache root (default: $DAGPIPE_CACHE or ./cache)")
        p.add_argument("--remote", metavar="URL", help="a remote cache behind --cache (s3://...): reads fall through to it, writes go to both (default: $DAGPIPE_REMOTE)")
        p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
        p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help="show tracebacks")
        return p

    p = graph_command("run", "Run a graph; only stages whose inputs, config or code changed run.")
    p.add_argument("--out", metavar="DIR", help="where final outputs go (default: $DAGPIPE_OUT or out, then /<graph name>)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress on stderr")
    p.add_argument("--strict", action="store_true", help="exit 2 when a stage warned (a suspicious input), after writing the outputs")
    p.add_argument(
        "--follow", metavar="DIR",
        help="live: run the frames written into DIR as they arrive, each after the one before, printing each frame's "
        "headline; Ctrl-C stops, the same command resumes",
    )
    p.add_argument("--poll", type=float, default=0.5, metavar="S", help="--follow: seconds between looks at DIR (default 0.5)")
    p.add_argument(
        "--executor", choices=["local", "processes", "dask"], default="local",
        help="where cache misses run: in this process, a process pool, or Dask distributed (default: local)",
    )
    p.add_argument("--workers", type=_positive, metavar="N", help="processes/dask: number of worker processes (dask: a LocalCluster)")
    p.add_argument("--scheduler", metavar="ADDRESS", help="dask: an existing cluster's scheduler (tls://host:8786; tcp:// only on a trusted network)")
    p.add_argument("--tls-ca-file", metavar="PEM", help="dask, tls:// scheduler: the certificate authority's certificate")
    p.add_argument("--tls-cert", metavar="PEM", help="dask, tls:// scheduler: this client's certificate")
    p.add_argument("--tls-key", metavar="PEM", help="dask, tls:// scheduler: this client's private key")
    p.set_defaults(func=cmd_run)
    p = graph_command("plan", "Show which stages would run and why, without running anything.")
    p.set_defaults(func=cmd_plan)
    p = graph_command("show", "Draw the DAG, coloured by status (ran in the last run, cached, would run).")
    p.add_argument(
        "--format", choices=["png", "mermaid", "dot"], default="png",
        help="png: a drawing (default ./graph.png); mermaid, dot: text on stdout (or -o FILE)",
    )
    p.add_argument("-o", "--output", metavar="FILE", help="where the drawing or text goes")
    p.set_defaults(func=cmd_show)

    def table_command(name: str, help_text: str) -> argparse.ArgumentParser:
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.add_argument("--cache", metavar="DIR")
        p.add_argument("--remote", metavar="URL", help="a remote cache behind --cache (s3://...): reads fall through to it, writes go to both (default: $DAGPIPE_REMOTE)")
        p.add_argument("--columns", metavar="A,B,...", help="metric columns to show (default: every scalar metric)")
        p.add_argument("--json", action="store_true")
        p.add_argument("-q", "--quiet", action="store_true")
        p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS)
        return p

    p = table_command("compare", "Run several graphs through the cache and tabulate their metrics.")
    p.add_argument("graphs", nargs="+", metavar="GRAPH")
    skips(p)
    overrides(p, " in every graph")
    p.add_argument("--markdown", metavar="FILE", help="also write the table as Markdown")
    p.set_defaults(func=cmd_compare)

    p = table_command("ablate", "Expand an ablation spec into variants, validate them all, run them through the cache.")
    p.add_argument("spec", metavar="SPEC", help="ablation spec (YAML)")
    skips(p)
    overrides(p, " in the base and every included graph, before the variants' own edits")
    p.add_argument("--out", metavar="DIR", help="where ablation.csv/.md/.json and each variant's outputs (DIR/<variant>/) go (default: out/<spec name>)")
    p.set_defaults(func=cmd_ablate)

    p = sub.add_parser("tune", help="Tune a graph's parameters over scenes with Optuna (a study that resumes), held-out scenes beside.")
    p.add_argument("spec", metavar="SPEC", help="tuning spec (YAML): base, space, objective, scenes, held_out")
    p.add_argument("--trials", type=_positive, metavar="N", help="trials in all, those already in the study included (default: the spec's)")
    p.add_argument("--cache", metavar="DIR", help="cache root, where the study lives too (default: $DAGPIPE_CACHE or ./cache)")
    p.add_argument("--remote", metavar="URL", help="a remote cache behind --cache (default: $DAGPIPE_REMOTE)")
    p.add_argument("--out", metavar="DIR", help="where tuning.md/.json and the best graph go (default: out/<spec name>)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress on stderr")
    p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS)
    p.set_defaults(func=cmd_tune)

    p = sub.add_parser(
        "diff", help="What differs between two runs: stages added, dropped or replaced, rewired inputs, config fields, metrics that moved.",
    )
    for name in ("a", "b"):
        p.add_argument(name, metavar=name.upper(), help="a graph file, a run's out directory, or SPEC.yaml@VARIANT (@base: the spec's base)")
    overrides(p, " on both sides (graph files and variants)")
    p.add_argument("--cache", metavar="DIR", help="where a graph's metrics are looked up (nothing runs; default: $DAGPIPE_CACHE or ./cache)")
    p.add_argument("--markdown", metavar="FILE", help="also write the difference as Markdown")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS)
    p.set_defaults(func=cmd_diff)

    p = sub.add_parser("report", help="Assemble the figures and tables of runs into one self-contained HTML page.")
    p.add_argument("out_dir", metavar="OUT_DIR", help="a run's out directory, or a directory of them (an ablation's out dir)")
    p.add_argument("-o", "--output", metavar="HTML", help="where the page goes (default: OUT_DIR/report.html)")
    p.add_argument("--metrics", metavar="A,B,...", help="scalar metrics to chart (default: all)")
    p.add_argument("--title", help="page title")
    p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS)
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("validate", help="Check graph files and ablation specs and report every problem.")
    p.add_argument("graphs", nargs="+", metavar="GRAPH")
    overrides(p, " in every graph")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS)
    p.set_defaults(func=cmd_validate)

    p = sub.add_parser("stages", help="List the registered stages with their ports and config fields.")
    p.add_argument("--json", action="store_true")
    p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS)
    p.set_defaults(func=cmd_stages)

    p = sub.add_parser("schema", help="Print a JSON Schema of graph files, for editors.")
    p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS)
    p.set_defaults(func=cmd_schema)

    p = sub.add_parser("cache", help="Inspect and clean the cache; push and pull entries to and from a remote one.")
    p.add_argument("action", choices=["ls", "du", "gc", "verify", "push", "pull"])
    p.add_argument("--cache", metavar="DIR", help="a cache directory or URL (default: $DAGPIPE_CACHE or ./cache)")
    p.add_argument("--remote", metavar="URL", help="push, pull: the remote cache (default: $DAGPIPE_REMOTE)")
    p.add_argument("--graph", action="append", metavar="GRAPH", help="push, pull: only the entries this graph needs (repeatable)")
    p.add_argument("--target", action="append", metavar="NODE", help="push, pull with --graph: only what NODE needs")
    p.add_argument("--json", action="store_true")
    p.add_argument("--max-age", type=_parse_age, metavar="AGE", help="gc: remove entries unused for AGE (e.g. 30d)")
    p.add_argument("--max-size", type=_parse_size, metavar="SIZE", help="gc: then remove least recently used until under SIZE (e.g. 20G)")
    p.add_argument("--keep", action="store_true", help="verify: report corrupt entries without discarding them")
    p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS)
    p.set_defaults(func=cmd_cache)
    return parser


def _error_json(exc: BaseException) -> dict[str, Any]:
    """The error as ``{"kind", "message", "file", "node", "field"}`` (and every problem of a graph)."""
    where: dict[str, Any] = {"file": None, "node": None, "field": None}
    if isinstance(exc, GraphError):
        kind = "graph"
        first = exc.problems[0] if exc.problems else None
        if first is not None:
            where = {"file": first.file, "node": first.node, "field": first.field}
        where["problems"] = [{"message": p.message, "file": p.file, "node": p.node, "field": p.field} for p in exc.problems]
    elif isinstance(exc, InputError):
        kind = "input"
        where = {"file": exc.file or exc.graph, "node": exc.node, "field": exc.field, "graph": exc.graph}
    elif isinstance(exc, StageError):
        kind, where["node"], where["stage"] = "stage", exc.node, exc.stage
    elif isinstance(exc, CacheError):
        kind, where["file"] = "cache", exc.path
    elif isinstance(exc, OutputError):
        kind, where["file"] = "output", exc.path
    elif isinstance(exc, _UsageError):
        kind = "usage"
    else:
        kind = "error" if isinstance(exc, DagpipeError) else "internal"
    message = str(exc) if kind != "internal" else f"{type(exc).__name__}: {exc}"
    return {"error": {"kind": kind, "message": message, **where}}


def _quiet_broken_pipe() -> int:
    """The reader of our output has gone (``dagpipe stages | head``): stop without a word, with the
    status of a process SIGPIPE ended (141), since what the command was to do is not all done.

    What is still buffered for the closed pipe goes to /dev/null, so that
    the interpreter's final flush does not complain either.
    """
    import os

    devnull = os.open(os.devnull, os.O_WRONLY)
    for stream in (sys.stdout, sys.stderr):
        try:
            os.dup2(devnull, stream.fileno())
        except (OSError, ValueError):
            pass
    return 128 + 13


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    # known before parsing, so that a command line argparse refuses is answered in JSON too
    wants_json, debug = "--json" in argv, "--debug" in argv
    try:
        try:
            parser = _parser()
            args = parser.parse_args(argv)
            _check_executor_options(parser, args)
            return _dispatch(args)
        except _UsageError as exc:
            if wants_json:
                _emit_json(_error_json(exc))
            exc.parser.print_usage(sys.stderr)
            _err(f"{exc.parser.prog}: error: {exc}")
            return 2
        except DagpipeError as exc:
            if debug:
                traceback.print_exc()
            if wants_json:
                _emit_json(_error_json(exc))
            _err(f"error: {exc}")
            return exc.exit_code
        except KeyboardInterrupt:
            _err("interrupted")
            return 130
        except BrokenPipeError:
            raise
        except Exception as exc:  # a bug in dagpipe or a stage module: say so plainly
            if debug:
                traceback.print_exc()
            if wants_json:
                _emit_json(_error_json(exc))
            _err(f"internal error: {type(exc).__name__}: {exc} (run with --debug for the traceback)")
            return 1
    except BrokenPipeError:
        return _quiet_broken_pipe()


def _check_executor_options(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    if getattr(args, "scheduler", None) and args.executor != "dask":
        raise _UsageError(parser, "--scheduler needs --executor dask")
    if getattr(args, "workers", None) and args.executor == "local":
        raise _UsageError(parser, "--workers needs --executor processes or dask")
    if getattr(args, "scheduler", None) and args.workers:
        raise _UsageError(parser, "give --workers (a new local cluster) or --scheduler (an existing one), not both")
    if getattr(args, "scheduler", None):
        from dagpipe.execution.executors import check_scheduler_address

        try:
            check_scheduler_address(args.scheduler)
        except ValueError as exc:
            raise _UsageError(parser, str(exc)) from None
    tls_given = [getattr(args, f"tls_{n}", None) for n in ("ca_file", "cert", "key")]
    if any(tls_given) and not all(tls_given):
        raise _UsageError(parser, "TLS needs all three of --tls-ca-file, --tls-cert and --tls-key")
    if any(tls_given) and not getattr(args, "scheduler", None):
        raise _UsageError(parser, "--tls-* files are for an existing cluster's tls:// --scheduler")


def _dispatch(args: argparse.Namespace) -> int:
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("dagpipe: %(levelname)s: %(message)s"))
    logger = logging.getLogger("dagpipe")
    logger.handlers[:] = [handler]
    logger.setLevel(logging.INFO)
    logger.propagate = False
    if getattr(args, "remote", None) and args.func is not cmd_cache:
        from dagpipe.cache import open_cache

        args.cache = open_cache(args.cache, remote=args.remote)  # runs and plans read through the layered cache
    code = int(args.func(args))
    sys.stdout.flush()  # here, where a reader gone away is handled, not at interpreter exit
    return code
