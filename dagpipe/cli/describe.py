"""The commands that describe: ``report`` (the HTML page of runs), ``validate``, ``stages`` and ``schema``."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from dagpipe.cli._common import (
    cache_options,
    debug_option,
    emit_json,
    err,
    json_option,
    out_root,
    override_options,
    overrides,
    parent,
)
from dagpipe.errors import GraphError, InputError
from dagpipe.fileio import safe_component


def add_commands(sub: Any) -> None:
    p = sub.add_parser(
        "report", help="Assemble the figures and tables of runs into one self-contained HTML page.", parents=[parent(debug_option)]
    )
    p.add_argument(
        "out_dir",
        metavar="OUT_DIR",
        nargs="+",
        help="a run's out directory, or a directory of them (an ablation's out dir); or the ids of recorded runs "
        "(dagpipe runs ls), whose outputs are exported from the cache first (to out/runs/)",
    )
    cache_options("the cache whose runs the ids name (default: $DAGPIPE_CACHE or ./cache)")(p)
    p.add_argument("-o", "--output", metavar="HTML", help="where the page goes (default: OUT_DIR/report.html)")
    p.add_argument("--metrics", metavar="A,B,...", help="scalar metrics to chart (default: all)")
    p.add_argument("--title", help="page title")
    p.set_defaults(func=cmd_report)

    p = sub.add_parser(
        "validate",
        help="Check graph files and ablation specs and report every problem.",
        parents=[parent(override_options(" in every graph"), json_option, debug_option)],
    )
    p.add_argument("graphs", nargs="+", metavar="GRAPH")
    p.set_defaults(func=cmd_validate)

    p = sub.add_parser(
        "stages", help="List the registered stages with their ports and config fields.", parents=[parent(json_option, debug_option)]
    )
    p.set_defaults(func=cmd_stages)

    p = sub.add_parser("schema", help="Print a JSON Schema of graph files, for editors.", parents=[parent(debug_option)])
    p.set_defaults(func=cmd_schema)


def cmd_report(args: argparse.Namespace) -> int:
    from dagpipe.presentation.report import write_report  # lazy, for start-up: pydantic, numpy

    metrics = args.metrics.split(",") if args.metrics else None
    path = write_report(_report_root(args), args.output, metrics=metrics, title=args.title)
    err(f"wrote {path}")
    return 0


def _report_root(args: argparse.Namespace) -> Path:
    """The folder to report: the one directory given, or the runs the ids name exported from the cache (one run's
    folder, or a folder holding several graph runs' folders)."""
    from dagpipe.cache import open_cache  # lazy, for start-up: xxhash, zarr
    from dagpipe.cli.runs import export_dir
    from dagpipe.execution.records import export_run  # lazy, for start-up: pydantic, numpy
    from dagpipe.studies.diff import recorded_run

    if len(args.out_dir) == 1 and Path(args.out_dir[0]).is_dir():
        return Path(args.out_dir[0])
    cache = open_cache(args.cache, remote=args.remote)
    records = []
    for reference in args.out_dir:
        record = None if Path(reference).exists() else recorded_run(reference, cache)
        if record is None:
            raise InputError(
                "neither a run's out directory nor the id of a recorded run (dagpipe runs ls)", file=reference, field="out_dir"
            )
        records.append(record)
    if len(records) == 1:
        root = export_dir(records[0])
        export_run(cache, records[0], root)
        return root
    several = [r for r in records if r.get("kind") != "run"]
    if several:
        raise InputError(
            f"run {several[0]['id']} is a {several[0].get('kind')} run: report it alone, or with the runs of one graph each",
            field="out_dir",
        )
    root = out_root() / "runs" / f"report-{records[0]['id']}-and-{len(records) - 1}"
    for record in records:
        export_run(cache, record, root / f"{safe_component(str(record.get('graph')))}@{record['id']}")
    return root


def cmd_validate(args: argparse.Namespace) -> int:
    from dagpipe.model.loader import load_graph  # lazy, for start-up: pydantic, numpy
    from dagpipe.model.registry import registry
    from dagpipe.studies.spec import expand, is_spec, load_spec
    from dagpipe.studies.tune import check_space, is_tune_spec, load_tune_spec

    edits = overrides(args)
    problems: list[Any] = []
    checked = []
    for path in args.graphs:
        try:
            if is_tune_spec(path):  # a tuning spec: its base with every end of every parameter
                spec = load_tune_spec(path)
                check_space(spec, registry())
                checked.append({"file": path, "kind": "tuning spec", "parameters": len(spec.space)})
                err(f"{path}: ok (tuning spec, {len(spec.space)} parameters)")
                continue
            if is_spec(path):  # an ablation spec: every variant it expands into
                ablation = load_spec(path)
                variants = expand(ablation, registry(), overrides=edits)
                if ablation.statistics is not None:
                    from dagpipe.studies.benchmark import check_pairs, scene_conditions  # lazy, for start-up: pydantic, numpy

                    check_pairs(ablation.statistics, [v.name for v in variants], scene_conditions(ablation.scenes))
                checked.append({"file": path, "kind": "ablation spec", "variants": len(variants)})
                err(f"{path}: ok (ablation spec, {len(variants)} variants)")
                continue
            graph = load_graph(path, edits)
        except GraphError as exc:
            problems.extend(exc.problems)
            continue
        checked.append({"file": path, "kind": "graph", "nodes": len(graph.nodes)})
        err(f"{path}: ok ({len(graph.nodes)} nodes)")
    if problems:
        raise GraphError(problems)
    if args.json:
        emit_json({"valid": checked})
    return 0


def cmd_stages(args: argparse.Namespace) -> int:
    from dagpipe.presentation.describe import describe_stages  # lazy, for start-up: pydantic, numpy

    described = describe_stages()
    if args.json:
        emit_json({"stages": described})
        return 0
    for info in described:
        ins = ", ".join(f"{p['name']}: {p['type']}" + (" (pinned)" if p["pinned"] else "") for p in info["inputs"]) or "-"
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
    from dagpipe.presentation.describe import graph_schema  # lazy, for start-up: pydantic, numpy

    emit_json(graph_schema())
    return 0
