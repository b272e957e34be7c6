"""The commands over many runs: ``compare``, ``ablate``, ``tune`` and ``diff``."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from dagpipe.cli._common import (
    cache_options,
    debug_option,
    emit_json,
    err,
    executor_options,
    hook_option,
    json_option,
    out_root,
    override_options,
    overrides,
    parent,
    plugin_hooks,
    positive,
    quiet_option,
    skip_option,
    tls_files,
    write_output,
)
from dagpipe.cli.progress import NodeLines, TrialLines, VariantLines
from dagpipe.errors import InputError
from dagpipe.fileio import safe_component
from dagpipe.tables import columns_of, render, scalars, table_json


def add_commands(sub: Any) -> None:
    table_command = parent(
        cache_options(),
        lambda p: p.add_argument("--columns", metavar="A,B,...", help="metric columns to show (default: every scalar metric)"),
        json_option,
        quiet_option,
        hook_option,
        debug_option,
    )

    help_text = "Run several graphs through the cache and tabulate their metrics."
    p = sub.add_parser(
        "compare", help=help_text, description=help_text, parents=[table_command, parent(skip_option, override_options(" in every graph"))]
    )
    p.add_argument("graphs", nargs="+", metavar="GRAPH")
    p.add_argument("--markdown", metavar="FILE", help="also write the table as Markdown (and as JSON beside it, FILE.json, for the report)")
    p.set_defaults(func=cmd_compare)

    help_text = "Expand an ablation spec into variants, validate them all, run them through the cache."
    where = " in the base and every included graph, before the variants' own edits"
    p = sub.add_parser(
        "ablate",
        help=help_text,
        description=help_text,
        parents=[table_command, parent(skip_option, override_options(where), executor_options)],
    )
    p.add_argument("spec", metavar="SPEC", help="ablation spec (YAML)")
    p.add_argument(
        "--out",
        metavar="DIR",
        help="where ablation.csv/.md/.json and each variant's outputs (DIR/<variant>/) go (default: out/<spec name>)",
    )
    p.set_defaults(func=cmd_ablate)

    p = sub.add_parser(
        "tune",
        help="Tune a graph's parameters over scenes with Optuna (a study that resumes), held-out scenes beside.",
        parents=[
            parent(
                cache_options(
                    "cache root, where the study lives too (default: $DAGPIPE_CACHE or ./cache)",
                    "a remote cache behind --cache (default: $DAGPIPE_REMOTE)",
                ),
                json_option,
                quiet_option,
                hook_option,
                debug_option,
                executor_options,
            )
        ],
    )
    p.add_argument("spec", metavar="SPEC", help="tuning spec (YAML): base, space, objective, scenes, held_out")
    p.add_argument("--trials", type=positive, metavar="N", help="trials in all, those already in the study included (default: the spec's)")
    p.add_argument("--out", metavar="DIR", help="where tuning.md/.json and the best graph go (default: out/<spec name>)")
    p.set_defaults(func=cmd_tune)

    p = sub.add_parser(
        "diff",
        help="What differs between two runs: stages added, dropped or replaced, rewired inputs, config fields, metrics that moved.",
        parents=[
            parent(
                override_options(" on both sides (graph files and variants)"),
                cache_options("where a graph's metrics are looked up (nothing runs; default: $DAGPIPE_CACHE or ./cache)", None),
                json_option,
                debug_option,
            )
        ],
    )
    what = "a graph file, a run's out directory, SPEC.yaml@VARIANT (@base: the spec's base) or a run's id (dagpipe runs ls)"
    p.add_argument("a", metavar="A", help=what)
    p.add_argument("b", metavar="B", nargs="?", help=what + "; left out, A is a run's id and B the run of its graph before it")
    p.add_argument("--markdown", metavar="FILE", help="also write the difference as Markdown")
    p.set_defaults(func=cmd_diff)


def cmd_compare(args: argparse.Namespace) -> int:
    from dagpipe.execution.runner import run  # lazy, for start-up: pydantic, numpy
    from dagpipe.model.loader import load_graph

    if args.markdown and Path(args.markdown).suffix.lower() == ".json":
        # the table's JSON goes beside the Markdown as FILE.json: the two would be one file, the JSON written over it
        raise InputError(
            "--markdown names the Markdown file (table.md); its JSON goes beside it as table.json", field="markdown", file=args.markdown
        )
    edits = overrides(args)
    graphs = [load_graph(path, edits).without(args.skip or []) for path in args.graphs]  # validate all before running any
    rows = []
    for graph in graphs:
        result = run(graph, cache=args.cache, hooks=[*([] if args.quiet else [NodeLines()]), *plugin_hooks(args)])
        ran = sum(1 for s in result.status.values() if s == "ran")
        rows.append({"graph": graph.name, **scalars(result.metrics), "ran": ran, "cached": len(result.status) - ran})
    columns = args.columns.split(",") if args.columns else columns_of(rows)
    if "graph" not in columns:
        columns.insert(0, "graph")
    text, markdown = render(rows, columns)
    if args.markdown:
        write_output(Path(args.markdown), markdown + "\n", "--markdown")
        table = table_json(rows, columns, title=Path(args.markdown).name)
        write_output(Path(args.markdown).with_suffix(".json"), json.dumps(table, indent=1, allow_nan=True) + "\n", "--markdown")
    if args.json:
        emit_json({"rows": rows})
    else:
        print(text)
    return 0


def cmd_ablate(args: argparse.Namespace) -> int:
    from dagpipe.cache import open_cache  # lazy, for start-up: pydantic, numpy
    from dagpipe.model.registry import registry  # lazy, for start-up: pydantic, numpy
    from dagpipe.studies.ablate import expand, load_spec, run_ablation

    spec = load_spec(args.spec)
    # every variant is valid, and every file it names is there, before anything runs
    variants = expand(spec, registry(), skip=args.skip or [], overrides=overrides(args))
    if spec.statistics is not None:  # the pairs name variants there are, before hundreds of runs
        from dagpipe.studies.benchmark import check_pairs, scene_conditions  # lazy, for start-up: pydantic, numpy

        check_pairs(spec.statistics, [v.name for v in variants], scene_conditions(spec.scenes))
    out = Path(args.out) if args.out else out_root() / safe_component(spec.name)

    # a benchmark exports each run's metrics only: its hundreds of runs would write gigabytes of maps and clouds
    result = run_ablation(
        variants,
        open_cache(args.cache),
        out,
        hooks=[*([] if args.quiet else [VariantLines(bar=not args.json)]), *plugin_hooks(args)],
        metrics_only=spec.statistics is not None,
        executor=args.executor,
        workers=args.workers,
        scheduler=args.scheduler,
        tls=tls_files(args),
        name=spec.name,
    )
    columns = args.columns.split(",") if args.columns else None
    result.write(out, columns)
    statistics = None
    if spec.statistics is not None:  # a benchmark: the paired statistics over its scenes
        from dagpipe.studies.benchmark import benchmark_statistics, scene_conditions, scene_seeds  # lazy, for start-up: pydantic, numpy

        statistics = benchmark_statistics(result.rows, spec.statistics, scene_conditions(spec.scenes), scene_seeds(spec.scenes))
        statistics.write(out)
    if args.json:
        emit_json({**result.as_json(), **({"statistics": statistics.as_json()} if statistics else {})})
    elif statistics is not None:
        print("\n\n".join(statistics.tables()))
        err(f"the {len(result.rows)} runs: {out / 'ablation.md'}; the statistics: {out / 'statistics.md'}")
    else:
        print(result.table(columns)[0])
    return 0


def cmd_tune(args: argparse.Namespace) -> int:
    from dagpipe.studies.tune import load_tune_spec, tune  # lazy, for start-up: pydantic, numpy

    spec = load_tune_spec(args.spec)
    out = Path(args.out) if args.out else out_root() / safe_component(spec.name)

    result = tune(
        spec,
        args.cache,
        out,
        trials=args.trials,
        hooks=[*([] if args.quiet else [TrialLines(bar=not args.json)]), *plugin_hooks(args)],
        executor=args.executor,
        workers=args.workers,
        scheduler=args.scheduler,
        tls=tls_files(args),
    )
    if args.json:
        emit_json(result.as_json())
    else:
        print(result.markdown())
    err(f"wrote {out / 'tuning.md'}, {out / 'tuning.json'} and {result.graph_file}")
    return 0


def cmd_diff(args: argparse.Namespace) -> int:
    from dagpipe.studies.diff import (  # lazy, for start-up: pydantic, numpy  # lazy, for start-up: pydantic, numpy
        diff,
        load_side,
        previous_run,
        recorded_run,
        side_of_record,
    )

    edits = overrides(args)
    if args.b is None:
        record = recorded_run(args.a, args.cache)
        if record is None:
            raise InputError(
                f"give two things to compare, or the id of a recorded run as A (not {args.a!r})", field="b", file="dagpipe diff"
            )
        result = diff(side_of_record(previous_run(record, args.cache)), side_of_record(record))
    else:
        result = diff(load_side(args.a, args.cache, edits), load_side(args.b, args.cache, edits))
    if args.markdown:
        write_output(Path(args.markdown), result.markdown() + "\n", "--markdown")
    if args.json:
        emit_json(result.as_json())
    else:
        print(result.text())
    return 0
