"""``dagpipe runs``: the record of every run made through a cache (:mod:`dagpipe.cache.runs`): list them,
show one, print its log, and export its outputs again from the cache."""

from __future__ import annotations

import argparse
import calendar
import json
import operator
import re
import time
from pathlib import Path
from typing import Any, Callable, Mapping

from dagpipe.cli._common import cache_options, debug_option, emit_json, err, json_option, out_root, parent, parse_age, positive
from dagpipe.errors import InputError
from dagpipe.fileio import safe_component
from dagpipe.tables import numeric, render

_CONDITION = re.compile(r"^\s*([A-Za-z_][\w.]*)\s*(<=|>=|!=|==|=|<|>)\s*(\S+)\s*$")
_OPERATORS: dict[str, Callable[[Any, Any], bool]] = {
    "<": operator.lt,
    "<=": operator.le,
    ">": operator.gt,
    ">=": operator.ge,
    "=": operator.eq,
    "==": operator.eq,
    "!=": operator.ne,
}


def add_commands(sub: Any) -> None:
    runs = sub.add_parser("runs", help="The record of every run through the cache: list, show, log, export.", description=__doc__)
    commands = runs.add_subparsers(dest="runs_command", required=True, metavar="COMMAND")
    common = parent(cache_options("the cache whose runs these are (default: $DAGPIPE_CACHE or ./cache)"), json_option, debug_option)

    p = commands.add_parser("ls", help="List the runs, oldest first.", parents=[common])
    p.add_argument("--graph", metavar="NAME", help="only the runs of this graph (a graph's, a spec's or a tuning's name)")
    p.add_argument("--kind", choices=["run", "frames", "ablation", "tuning"], help="only runs of this kind")
    p.add_argument("--since", metavar="AGE", type=parse_age, help="only the runs younger than this (12h, 7d)")
    p.add_argument(
        "--where",
        action="append",
        metavar="METRIC<VALUE",
        help="only runs whose metric compares so (<, <=, >, >=, =, !=; repeatable; a dataset's: its mean over frames)",
    )
    p.add_argument("--metric", action="append", metavar="NAME", help="a metric to show as a column (repeatable)")
    p.add_argument("--last", type=positive, metavar="N", help="only the last N runs")
    p.set_defaults(func=cmd_ls)

    p = commands.add_parser("show", help="What one run was: its code, configs set, stages, metrics and outputs.", parents=[common])
    p.add_argument("run", metavar="ID", help="a run's id, a prefix of exactly one, or latest")
    p.set_defaults(func=cmd_show)

    p = commands.add_parser("log", help="Print what a run said (INFO and above).", parents=[common])
    p.add_argument("run", metavar="ID", help="a run's id, a prefix of exactly one, or latest")
    p.set_defaults(func=cmd_log)

    p = commands.add_parser(
        "export",
        help="Write a run's outputs again from the cache, as its run wrote them (after later runs replaced them).",
        parents=[common],
    )
    p.add_argument("run", metavar="ID", help="a run's id, a prefix of exactly one, or latest")
    p.add_argument("--out", metavar="DIR", help="where they go (default: out/runs/<graph>@<id>)")
    p.set_defaults(func=cmd_export)


def _records(args: argparse.Namespace) -> Any:
    from dagpipe.cache import open_cache  # lazy, for start-up: xxhash, zarr

    return open_cache(args.cache, remote=args.remote).runs


def run_metrics(record: Mapping[str, Any]) -> dict[str, float]:
    """A run's scalar metrics by name: a graph run's own, a dataset's means over its frames, a tuning's numbers
    (``best_value``, ``trials``)."""
    if record.get("kind") == "frames":
        found = {name: v.get("mean") for name, v in (record.get("aggregate") or {}).items()}
    elif record.get("kind") == "tuning":
        found = dict(record.get("tuning") or {})
    else:
        found = dict(record.get("metrics") or {})
    return numeric(found)


def _condition(text: str) -> tuple[str, Callable[[Any, Any], bool], float]:
    match = _CONDITION.match(text)
    value = None
    if match:
        try:
            value = float(match.group(3))
        except ValueError:
            value = None
    if match is None or value is None:
        raise InputError(f"{text!r}: write a metric, a comparison and a number, e.g. error_mm<10", field="where")
    return match.group(1), _OPERATORS[match.group(2)], value


def cmd_ls(args: argparse.Namespace) -> int:
    conditions = [_condition(c) for c in args.where or []]
    since = time.time() - args.since if args.since is not None else None
    listed = []
    for record in _records(args).records():
        if args.graph and record.get("graph") != args.graph or args.kind and record.get("kind") != args.kind:
            continue
        if since is not None and calendar.timegm(time.strptime(record["time"], "%Y-%m-%dT%H:%M:%SZ")) < since:
            continue
        listed.append(record)
    _check_metrics(listed, args.metric or [], "metric")
    _check_metrics(listed, [name for name, _, _ in conditions], "where")
    chosen = []
    for record in listed:
        values = [run_metrics(record).get(name) for name, _, _ in conditions]
        if not all(isinstance(v, (int, float)) and compare(v, limit) for v, (_, compare, limit) in zip(values, conditions)):
            continue
        chosen.append(record)
    if args.last is not None:
        chosen = chosen[-args.last :]
    metrics = list(dict.fromkeys([*(args.metric or []), *(name for name, _, _ in conditions)]))
    rows = [
        {
            "id": r["id"],
            "time": r["time"],
            "kind": r.get("kind"),
            "graph": r.get("graph"),
            "status": r.get("status"),
            "seconds": r.get("seconds"),
            **{m: run_metrics(r).get(m) for m in metrics},
        }
        for r in chosen
    ]
    if args.json:
        emit_json({"runs": rows})
    elif rows:
        print(render(rows, ["id", "time", "kind", "graph", "status", "seconds", *metrics])[0])
    else:
        err("no runs recorded that match")
    return 0


def _check_metrics(records: list[Mapping[str, Any]], names: list[str], option: str) -> None:
    """A metric that none of the runs has is a typo or another graph's: refused, with the names they have (a
    filter on it would list nothing, and a column would be all blanks, without a word)."""
    from dagpipe.model.raw import did_you_mean  # lazy, for start-up: pydantic

    known = sorted({name for r in records for name in run_metrics(r)})
    for name in names:
        if records and name not in known:
            raise InputError(
                f"no run listed has a metric '{name}'{did_you_mean(name, known)}; their metrics: {', '.join(known[:12])}"
                + (", ..." if len(known) > 12 else ""),
                field=option,
            )


def _code_line(code: Mapping[str, Any]) -> str:
    dirty = " (with uncommitted changes)" if code.get("dirty") else ""
    return f"{code.get('repository')} at {str(code.get('commit'))[:12]}{dirty}"


def cmd_show(args: argparse.Namespace) -> int:
    record = _records(args).get(args.run)
    if args.json:
        emit_json(record)
        return 0
    lines = [
        f"run {record['id']}: {record.get('kind')} of {record.get('graph')}, {record.get('status')}",
        f"  started {record.get('time')} on {record.get('host')}, {record.get('seconds')} s",
    ]
    if record.get("error"):
        lines.append(f"  error: {record['error']}")
    if record.get("graph_file"):
        lines.append(f"  graph file: {record['graph_file']}")
    lines += [f"  code: {_code_line(c)}" for c in record.get("code") or []]
    lines += [f"  set: {name} = {json.dumps(value)}" for name, value in (record.get("set") or {}).items()]
    versions = record.get("versions") or {}
    if versions:
        lines.append("  versions: " + ", ".join(f"{k} {v}" for k, v in versions.items()))
    stages = record.get("stages") or []
    if stages:
        ran = sum(1 for s in stages if s.get("status") == "ran")
        lines.append(f"  stages: {ran} ran, {len(stages) - ran} cached")
        lines += [f"    {s['id']:<22} {s.get('stage', ''):<22} {s.get('status', ''):<8} {s.get('seconds', 0):8.3f} s" for s in stages]
    for part in record.get("frames") or record.get("variants") or []:
        lines.append(f"  {part.get('name')}: {part.get('status', 'ok')}, {part.get('ran')} ran, {part.get('cached')} cached")
    metrics = numeric(record.get("metrics"))
    if metrics:
        lines.append("  metrics:")
        lines += [f"    {k:<40} {v:.6g}" for k, v in metrics.items()]
    outputs = record.get("outputs") or {}
    if record.get("out_dir"):
        lines.append(f"  outputs in {record['out_dir']}" + (f" ({len(outputs)}: {', '.join(outputs)})" if outputs else ""))
    print("\n".join(lines))
    return 0


def cmd_log(args: argparse.Namespace) -> int:
    print(_records(args).log(args.run), end="")
    return 0


def export_dir(record: Mapping[str, Any]) -> Path:
    """Where ``runs export`` puts a run's outputs by default: ``out/runs/<graph>@<id>``."""
    return out_root() / "runs" / f"{safe_component(str(record.get('graph')))}@{record['id']}"


def cmd_export(args: argparse.Namespace) -> int:
    from dagpipe.cache import open_cache  # lazy, for start-up: xxhash, zarr
    from dagpipe.execution.records import export_run  # lazy, for start-up: pydantic, numpy

    cache = open_cache(args.cache, remote=args.remote)
    record = cache.runs.get(args.run)
    out = Path(args.out) if args.out else export_dir(record)
    written = export_run(cache, record, out)
    if args.json:
        emit_json({"run": record["id"], "written": [str(p) for p in written]})
    else:
        err(f"run {record['id']}: its outputs are in {out}")
    return 0
