"""What differs between two runs: stages added, dropped or replaced, rewired inputs, config fields, and
the metrics that moved.

A side of a comparison is a graph file, a run's out directory (its
``run.json`` records every node's stage, config and inputs) or a variant of
an ablation spec (``SPEC.yaml@VARIANT``, ``@base`` for its base). A graph
file's or a variant's metrics come from the cache when its metrics node is
there; nothing is computed.
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from dagpipe.cache.runs import LATEST
from dagpipe.errors import InputError
from dagpipe.fileio import read_json
from dagpipe.model.graph import Graph, did_you_mean, node_inputs
from dagpipe.model.loader import load_graph
from dagpipe.model.registry import registry
from dagpipe.tables import format_cell, scalars

__all__ = ["Side", "GraphDiff", "diff", "side_of_graph", "side_of_run", "load_side"]

# Two float metrics closer than this (relative) are the same number printed twice, not a change.
_SAME = 1e-9


@dataclass(frozen=True)
class Side:
    """One side of a comparison: its nodes (stage, config, inputs) and, when known, its metrics."""

    label: str
    nodes: Mapping[str, Mapping[str, Any]]
    metrics: Mapping[str, Any] | None = None
    configs_known: bool = True  # False: a run.json from before configs were recorded


_RUN_REFERENCE = re.compile(r"^\d{8}(-\d{0,6}(\.\d{0,3}(-[0-9a-f]{0,6})?)?)?$")


def side_of_graph(graph: Graph, label: str | None = None, metrics: Mapping[str, Any] | None = None) -> Side:
    nodes = {
        n: {"stage": graph.nodes[n].stage.name, "config": graph.nodes[n].config_json, "inputs": node_inputs(graph, n)}
        for n in graph.order()
    }
    return Side(label or graph.name, nodes, metrics)


def side_of_run(directory: str | os.PathLike[str], summary: Mapping[str, Any] | None = None, label: str | None = None) -> Side:
    """A run's out directory (or its ``run.json`` already read, as ``summary``; ``label``: the side's name, by
    default the directory's)."""
    path = Path(directory)
    if summary is None:
        try:
            summary = read_json(path / "run.json")
        except (OSError, ValueError) as exc:
            raise InputError(f"not a run's out directory: its run.json cannot be read ({exc})", file=str(path)) from None
    problem = _run_record_problem(summary)
    if problem:
        raise InputError(f"not a run's record: its run.json {problem}", file=str(path / "run.json"))
    stages = summary.get("stages") or []
    nodes = {
        s["id"]: {"stage": s.get("stage"), "config": s.get("config") or {}, "inputs": s.get("inputs") or {}} for s in stages if "id" in s
    }
    known = all("config" in s for s in stages)
    return Side(label or path.name or str(path), nodes, summary.get("metrics") or {}, configs_known=known)


def _run_record_problem(summary: Any) -> str | None:
    """What keeps ``summary`` from being a run's record as ``dagpipe run`` writes it (None: nothing)."""
    if not isinstance(summary, dict):
        return f"holds {type(summary).__name__ if summary is not None else 'null'}, not a run's record (an object)"
    stages = summary.get("stages")
    if stages is not None and not (isinstance(stages, list) and all(isinstance(s, dict) for s in stages)):
        return "has 'stages' that are not a list of the stages' records"
    for s in stages or []:
        for key in ("config", "inputs"):
            if s.get(key) is not None and not isinstance(s[key], dict):
                return f"has a stage whose '{key}' is not an object"
    if summary.get("metrics") is not None and not isinstance(summary["metrics"], dict):
        return "has 'metrics' that are not an object"
    return None


def _cached_metrics(graph: Graph, cache: Any) -> Mapping[str, Any] | None:
    """The metrics node's summary when it is in the cache (nothing runs), else None."""
    from dagpipe.execution.runner import plan  # lazy, for start-up: xxhash
    from dagpipe.model.dataset import expand_frames

    if graph.metrics is None or expand_frames(graph) is not None:  # a dataset's metrics are per frame
        return None
    reports = plan(graph, cache, targets=[graph.metrics])
    last = reports[-1]
    if any(r.status != "cached" for r in reports) or last.key is None:
        return None
    store = cache.store
    info = store.lookup(last.key)
    if info is None:
        return None
    value = store.load(info, next(iter(graph.nodes[graph.metrics].stage.outputs)))
    return value.summary() if hasattr(value, "summary") else None


def load_side(reference: str, cache: Any = None, overrides: Mapping[str, Any] | None = None) -> Side:
    """A side from what the command line names: a run directory, a graph file or ``SPEC.yaml@VARIANT``."""
    from dagpipe.cache import open_cache  # lazy, for start-up: xxhash

    path = Path(reference)
    if path.is_dir():
        return side_of_run(path)
    spec_file, _, variant = reference.rpartition("@") if "@" in reference and not path.exists() else ("", "", "")
    if spec_file:
        from dagpipe.studies.spec import expand, is_spec, load_spec  # lazy, for start-up: dagpipe.studies.spec

        if not Path(spec_file).is_file() or not is_spec(spec_file):
            raise InputError("not an ablation spec (SPEC.yaml@VARIANT names a variant of one)", file=spec_file)
        variants = {v.name: v for v in expand(load_spec(spec_file), registry(), overrides=overrides)}
        if variant not in variants:
            raise InputError(
                f"the spec has no variant '{variant}'{did_you_mean(variant, list(variants))}; its variants: {', '.join(variants)}",
                file=spec_file,
                field="variant",
            )
        graph = variants[variant].graph
        return side_of_graph(graph, f"{Path(spec_file).stem}@{variant}", _cached_metrics(graph, open_cache(cache)))
    if not path.exists():
        record = recorded_run(reference, cache)
        if record is None:
            raise InputError("no such graph file, run directory, SPEC.yaml@VARIANT or run id (`dagpipe runs ls`)", file=reference)
        return side_of_record(record)

    graph = load_graph(path, overrides)
    return side_of_graph(graph, path.stem, _cached_metrics(graph, open_cache(cache)))


def recorded_run(reference: str, cache: Any = None) -> dict[str, Any] | None:
    """The record of the run ``reference`` names (an id, or a prefix of exactly one) in the cache's runs; None
    where no run's id starts so."""
    from dagpipe.cache import open_cache  # lazy, for start-up: xxhash

    if not (_RUN_REFERENCE.match(reference) or reference == LATEST):
        return None
    runs = open_cache(cache).runs
    ids = runs.ids()
    if not ids or (reference != LATEST and not any(i.startswith(reference) for i in ids)):
        return None
    return runs.get(reference)  # one run, or the error that the prefix names several


def side_of_record(record: Mapping[str, Any]) -> Side:
    """One graph run's record (``dagpipe runs``) as a side; a dataset's, an ablation's or a tuning's is refused
    (their parts are runs of their own: export it, and compare its folders)."""
    if record.get("kind") != "run" or not record.get("stages"):
        raise InputError(
            f"run {record['id']} is a {record.get('kind')} run ({record.get('status')}): diff compares one graph's runs; "
            f"`dagpipe runs export {record['id']}` writes its parts as run folders to compare",
            field="run",
        )
    return side_of_run(record.get("out_dir") or ".", record, label=f"{record.get('graph')}@{record['id']}")


def previous_run(record: Mapping[str, Any], cache: Any = None) -> dict[str, Any]:
    """The run of the same graph just before ``record``'s (for ``dagpipe diff ID``)."""
    from dagpipe.cache import open_cache  # lazy, for start-up: xxhash

    before = open_cache(cache).runs.previous(record)
    if before is None:
        raise InputError(
            f"run {record['id']} is the first recorded run of {record.get('graph')}: name the run to compare with", field="run"
        )
    return before


def _moved(a: Any, b: Any) -> bool:
    if isinstance(a, bool) or isinstance(b, bool) or not isinstance(a, (int, float)) or not isinstance(b, (int, float)):
        return bool(a != b)
    if math.isnan(a) or math.isnan(b):  # a number that became NaN moved; NaN on both sides did not
        return math.isnan(a) != math.isnan(b)
    if math.isinf(a) or math.isinf(b):
        return a != b
    return abs(a - b) > _SAME * max(abs(a), abs(b), 1e-300)


@dataclass
class GraphDiff:
    """What differs from side ``a`` to side ``b``."""

    a: str
    b: str
    added: list[tuple[str, str]] = field(default_factory=list)  # (node, stage)
    dropped: list[tuple[str, str]] = field(default_factory=list)
    replaced: list[tuple[str, str, str]] = field(default_factory=list)  # (node, stage in a, stage in b)
    rewired: list[tuple[str, str, str | None, str | None]] = field(default_factory=list)  # (node, port, a, b)
    config: list[tuple[str, str, Any, Any]] = field(default_factory=list)  # (node, field, a, b)
    metrics: list[tuple[str, Any, Any]] = field(default_factory=list)  # (metric, a, b), the ones that moved
    unchanged_metrics: int = 0
    metrics_unknown: list[str] = field(default_factory=list)  # the sides whose metrics are not known
    configs_known: bool = True

    @property
    def same_graph(self) -> bool:
        return not (self.added or self.dropped or self.replaced or self.rewired or self.config)

    def changes(self, wiring: bool = True) -> list[str]:
        """The graph's differences, one phrase each, in the order a reader needs them; without
        ``wiring``, the inputs a drop or an insert rewired are left out (they follow from it)."""
        words = [f"dropped {n} ({s})" if n != s else f"dropped {n}" for n, s in self.dropped]
        words += [f"added {n} ({s})" if n != s else f"added {n}" for n, s in self.added]
        words += [f"{n}: {a} -> {b}" for n, a, b in self.replaced]
        words += [f"{n}.{f}: {_value(a)} -> {_value(b)}" for n, f, a, b in self.config]
        if wiring or not words:
            words += [f"{n}.{p} <- {b or '(none)'} (was {a or '(none)'})" for n, p, a, b in self.rewired]
        return words

    def summary(self) -> str:
        """One line: the changes (the rewiring a drop or an insert implies left out), or "the same graph"."""
        return "; ".join(self.changes(wiring=False)) or "the same graph"

    def text(self) -> str:
        lines = [f"{self.a} -> {self.b}"]
        if not self.configs_known:
            lines.append("  (a run.json from an older dagpipe records no configs: only stages are compared)")
        lines += [f"  {c}" for c in self.changes()] or ["  the same graph: same stages, inputs and config"]
        if self.metrics_unknown:
            lines.append(
                f"metrics: not known for {' and '.join(self.metrics_unknown)} "
                "(a graph's metrics are read from the cache once it has run; nothing runs here)"
            )
        elif self.metrics:
            width = max(len(m) for m, _, _ in self.metrics)
            lines.append(f"metrics that moved ({len(self.metrics)}; {self.unchanged_metrics} unchanged):")
            for name, a, b in self.metrics:
                lines.append(f"  {name:<{width}}  {format_cell(a):>10} -> {format_cell(b):<10}{change_text(a, b)}")
        else:
            lines.append(f"metrics: none moved ({self.unchanged_metrics} compared)")
        return "\n".join(lines)

    def markdown(self) -> str:
        rows = [f"**{self.a} → {self.b}**", ""]
        rows += [f"- {c}" for c in self.changes()] or ["- the same graph"]
        if not self.metrics_unknown and self.metrics:
            rows += ["", "| metric | " + self.a + " | " + self.b + " | change |", "|---|---:|---:|---:|"]
            rows += [f"| {m} | {format_cell(a)} | {format_cell(b)} | {change_text(a, b).strip()} |" for m, a, b in self.metrics]
        return "\n".join(rows)

    def as_json(self) -> dict[str, Any]:
        return {
            "a": self.a,
            "b": self.b,
            "added": [{"node": n, "stage": s} for n, s in self.added],
            "dropped": [{"node": n, "stage": s} for n, s in self.dropped],
            "replaced": [{"node": n, "a": a, "b": b} for n, a, b in self.replaced],
            "rewired": [{"node": n, "port": p, "a": a, "b": b} for n, p, a, b in self.rewired],
            "config": [{"node": n, "field": f, "a": a, "b": b} for n, f, a, b in self.config],
            "metrics": [{"metric": m, "a": a, "b": b} for m, a, b in self.metrics],
            "unchanged_metrics": self.unchanged_metrics,
            "metrics_unknown": self.metrics_unknown,
            "configs_known": self.configs_known,
            "summary": self.summary(),
        }


def _value(value: Any) -> str:
    if isinstance(value, str):
        return repr(value)
    return format_cell(value) if isinstance(value, float) else str(value)


def _finite_numbers(a: Any, b: Any) -> bool:
    return all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in (a, b))


def change_text(a: Any, b: Any) -> str:
    """``  +0.5 (+2.0 %)``: the change from ``a`` to ``b``, when both are finite numbers."""
    if not _finite_numbers(a, b):
        return ""
    delta = b - a
    relative = f" ({100 * delta / abs(a):+.1f} %)" if a else ""
    return f"  {'+' if delta >= 0 else ''}{format_cell(delta)}{relative}"


def relative_change(a: Any, b: Any) -> float:
    """|b - a| / |a| (infinite from zero, or when either is not a finite number): how far a metric moved."""
    if not _finite_numbers(a, b):
        return math.inf
    return abs(b - a) / abs(a) if a else math.inf


def diff(a: Side, b: Side) -> GraphDiff:
    """What differs from ``a`` to ``b``."""
    result = GraphDiff(a.label, b.label, configs_known=a.configs_known and b.configs_known)
    for node_id, record in a.nodes.items():
        if node_id not in b.nodes:
            result.dropped.append((node_id, str(record["stage"])))
    for node_id, record in b.nodes.items():
        if node_id not in a.nodes:
            result.added.append((node_id, str(record["stage"])))
            continue
        before = a.nodes[node_id]
        if before["stage"] != record["stage"]:
            result.replaced.append((node_id, str(before["stage"]), str(record["stage"])))
        elif result.configs_known:
            old, new = before.get("config") or {}, record.get("config") or {}
            result.config += [(node_id, f, old.get(f), new.get(f)) for f in dict.fromkeys([*old, *new]) if old.get(f) != new.get(f)]
        if result.configs_known:
            old_in, new_in = before.get("inputs") or {}, record.get("inputs") or {}
            result.rewired += [
                (node_id, p, old_in.get(p), new_in.get(p)) for p in dict.fromkeys([*old_in, *new_in]) if old_in.get(p) != new_in.get(p)
            ]
    result.metrics_unknown = [side.label for side in (a, b) if side.metrics is None]
    if result.metrics_unknown:
        return result
    old_m, new_m = scalars(a.metrics), scalars(b.metrics)
    for name in dict.fromkeys([*old_m, *new_m]):
        if _moved(old_m.get(name), new_m.get(name)):
            result.metrics.append((name, old_m.get(name), new_m.get(name)))
        else:
            result.unchanged_metrics += 1
    return result
