"""An ablation spec: the file, and the variants it expands into (each a graph built and validated).

A spec file (YAML, data only)::

    name: ablation_v6
    base: v6.yaml                  # relative to the spec
    include: [v1.yaml, v2.yaml]    # whole graph files as variants
    skip: [figures]                # nodes every variant leaves out (with what needs them)
    variants:                      # edits of the base
      - {name: no_mad_global, drop: [mad_global]}
      - {name: wide_guided, set: {guided_filter.radius: 8}}
      - {replace: {disparity: {stage: defom, config: {encoder: vits}}}}
    sweeps:                        # each a grid over its parameters
      - {mad_global.tau_mad: [2.5, 3.0, 3.5, 4.0]}
    across:                        # every variant above once per edit: NAME+EDIT
      - {name: sgbm}               # no change
      - {name: defom, replace: {disparity: {stage: defom}}}

The base itself is the first variant (``base``). ``across`` edits have
the keys of a variant and a name each; they multiply, so V1–V6 × two
front ends is six included graphs and two ``across`` edits. Every variant is built and
validated before anything runs (:mod:`dagpipe.studies.ablate` runs them).
"""

from __future__ import annotations

import itertools
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from dagpipe.errors import GraphError, Problem, quote
from dagpipe.fileio import safe_component
from dagpipe.model.edits import apply_overrides, drop_node, replace_stage
from dagpipe.model.graph import Graph, RawGraph, build_graph, did_you_mean
from dagpipe.model.loader import load_raw, read_yaml
from dagpipe.model.primitives import Stage
from dagpipe.model.raw import good_name
from dagpipe.studies.benchmark import parse_scenes, parse_statistics, scene_edits

__all__ = ["Spec", "Variant", "apply_edits", "expand", "is_spec", "load_spec"]

SPEC_KEYS = ("name", "base", "include", "variants", "sweeps", "across", "description", "skip", "scenes", "statistics")
VARIANT_KEYS = ("name", "drop", "set", "replace")


@dataclass(frozen=True)
class Variant:
    name: str
    changes: tuple[str, ...]
    graph: Graph


@dataclass
class Spec:
    name: str
    file: str
    base: Path | None
    include: list[Path] = field(default_factory=list)
    variants: list[dict[str, Any]] = field(default_factory=list)
    sweeps: list[dict[str, list[Any]]] = field(default_factory=list)
    skip: list[str] = field(default_factory=list)
    across: list[dict[str, Any]] = field(default_factory=list)
    statistics: Any = None  # a benchmark's StatisticsSpec (dagpipe.studies.benchmark)
    scenes: Any = None  # its ScenesSpec


def is_spec(path: str | os.PathLike[str]) -> bool:
    """Whether the file is an ablation spec rather than a graph file (it names a base or includes
    graphs, and has no nodes of its own)."""
    data = read_yaml(Path(path))
    return not {"nodes", "extends"} & data.keys() and bool({"base", "include", "variants", "sweeps", "across"} & data.keys())


def load_spec(path: str | os.PathLike[str]) -> Spec:
    path = Path(path)
    file = str(path)
    data = read_yaml(path)
    problems = [Problem(f"unknown key '{k}'{did_you_mean(str(k), SPEC_KEYS)}", file=file, field=str(k)) for k in data if k not in SPEC_KEYS]

    def listed(key: str) -> list[Any]:
        value = data.get(key) or []
        if not isinstance(value, list):
            problems.append(Problem("must be a list", file=file, field=key))
            return []
        return value

    scenes = parse_scenes(data.get("scenes"), file, problems)
    statistics = parse_statistics(data.get("statistics"), file, problems)
    base = data.get("base")
    if not good_name(data.get("name", path.stem)):
        problems.append(
            Problem(
                f"a spec name is a word of at most 100 characters without '/' (it names the out directory), got {quote(data.get('name'))}",
                file=file,
                field="name",
            )
        )
    spec = Spec(
        name=str(data.get("name", path.stem)),
        file=file,
        base=(path.parent / base) if isinstance(base, str) else None,
        include=[path.parent / str(p) for p in listed("include")],
        variants=listed("variants"),
        sweeps=listed("sweeps"),
        skip=[str(n) for n in listed("skip")],
        across=listed("across") + (scene_edits(scenes) if scenes is not None else []),
        statistics=statistics,
        scenes=scenes,
    )
    if scenes is not None and data.get("across"):
        problems.append(
            Problem(
                "scenes multiply every variant already: give the front ends as variants or includes, not 'across'",
                file=file,
                field="across",
            )
        )
    for index, edit in enumerate(spec.across):
        if not isinstance(edit, Mapping) or not good_name(edit.get("name")):
            problems.append(
                Problem(
                    "an 'across' edit is a mapping with a 'name' (a word without '/'; it is appended to each variant's name)",
                    file=file,
                    field=f"across[{index}]",
                )
            )
    across_names = [str(e.get("name")) for e in spec.across if isinstance(e, Mapping)]
    for name in sorted({n for n in across_names if across_names.count(n) > 1}):
        problems.append(Problem(f"two 'across' edits are called '{name}'", file=file, field="across"))
    if spec.base is None and (spec.variants or spec.sweeps):
        problems.append(Problem("variants and sweeps need a 'base' graph file", file=file, field="base"))
    if spec.base is None and not spec.include:
        problems.append(Problem("give a 'base' graph file and/or graph files to 'include'", file=file))
    if problems:
        raise GraphError(problems)
    return spec


def apply_edits(raw: RawGraph, edits: Mapping[str, Any], registry: Mapping[str, Stage], where: str, base_dir: Path) -> list[str]:
    """Apply one variant's edits to ``raw``; return what changed, in words."""
    changes: list[str] = []
    problems: list[Problem] = []
    for key in edits:
        if key not in VARIANT_KEYS:
            problems.append(Problem(f"unknown key '{key}'{did_you_mean(str(key), VARIANT_KEYS)}", file=where, field=str(key)))
    for node_id, spec in (edits.get("replace") or {}).items():
        if node_id not in raw.nodes:
            problems.append(
                Problem(f"cannot replace unknown node{did_you_mean(node_id, raw.nodes)}", file=where, node=node_id, field="replace")
            )
            continue
        if not isinstance(spec, Mapping) or "stage" not in spec:
            problems.append(Problem("replace needs {stage: NAME, config: {...}}", file=where, node=node_id, field="replace"))
            continue
        node = raw.nodes[node_id]
        replace_stage(raw, node_id, str(spec["stage"]), registry, source=where, base_dir=base_dir, config=spec.get("config") or {})
        node.inputs.update({str(k): v for k, v in (spec.get("inputs") or {}).items()})
        node.file = where  # the node as it now stands (stage, config afresh) is the variant's: errors point there
        changes.append(f"{node_id} -> {node.stage}")
    for node_id in edits.get("drop") or []:
        problems += drop_node(raw, str(node_id), registry, file=where)
        changes.append(f"drop {node_id}")
    settings = edits.get("set") or {}
    if settings:
        try:
            apply_overrides(raw, settings, registry, source=where)
        except GraphError as exc:
            problems += exc.problems
        changes += [f"{k}={v}" for k, v in settings.items()]
    if problems:
        raise GraphError(problems)
    return changes


def expand(
    spec: Spec,
    registry: Mapping[str, Stage],
    *,
    skip: list[str] | None = None,
    overrides: Mapping[str, Any] | None = None,
) -> list[Variant]:
    """Every variant as a validated graph, less the nodes skipped (the spec's and ``skip``); raises one
    GraphError listing every problem.

    ``overrides`` (``{"node.field": value}``, as ``--set`` gives them) change
    the base and every included graph before the variants' own edits, so a
    variant that sets the same field (a sweep) still varies it.
    """
    problems: list[Problem] = []
    # a scene's edits come after the command line's: a field both set would silently take the scene's value
    for key in sorted(set(overrides or {}) & {k for edit in spec.across for k in (edit.get("set") or {})}):
        problems.append(
            Problem(
                f"--set {key} is set by the spec's scenes too, whose value every variant would take instead: change it in "
                "the spec's scenes (or across)",
                file=spec.file,
                field=key,
            )
        )

    def overridden(raw: RawGraph, label: str) -> bool:
        if not overrides:
            return True
        try:
            apply_overrides(raw, overrides, registry)
        except GraphError as exc:
            problems.extend(Problem(p.message, file=f"{p.file} (in {label})", node=p.node, field=p.field) for p in exc.problems)
            return False
        return True

    variants: list[Variant] = []
    skipped = [*spec.skip, *(skip or [])]
    base_dir = Path(spec.file).parent

    def build(name: str, raw: RawGraph, changes: list[str]) -> None:
        raw.name = name
        try:
            variants.append(Variant(name, tuple(changes), build_graph(raw, registry).without(skipped)))
        except GraphError as exc:
            problems.extend(Problem(p.message, file=f"{spec.file}: variant '{name}'", node=p.node, field=p.field) for p in exc.problems)

    def add(name: str, raw: RawGraph, changes: list[str]) -> None:
        if not spec.across:
            build(name, raw, changes)
        for edit in spec.across:
            combined, label = raw.copy(), f"{name}+{edit['name']}"
            try:
                more = apply_edits(
                    combined, {k: v for k, v in edit.items() if k != "name"}, registry, f"{spec.file}: variant '{label}'", base_dir
                )
            except GraphError as exc:
                problems.extend(exc.problems)
                continue
            build(label, combined, [*changes, *more])

    for path in spec.include:
        try:
            raw = load_raw(path, registry)
        except GraphError as exc:
            problems.extend(exc.problems)
            continue
        if overridden(raw, str(path)):
            add(raw.name, raw, [f"graph {path.name}"])
    if spec.base is not None:
        try:
            base = load_raw(spec.base, registry)
        except GraphError as exc:
            raise GraphError([*problems, *exc.problems]) from None
        if not overridden(base, str(spec.base)):
            raise GraphError(problems)
        if overrides:  # a value --set gave that the base refuses is one problem, not one per variant
            try:
                build_graph(base.copy(), registry)
            except GraphError as exc:
                raise GraphError([*problems, *exc.problems]) from None
        add("base", base.copy(), [])
        edits = list(spec.variants)
        for sweep in spec.sweeps:
            if not isinstance(sweep, Mapping) or not all(isinstance(v, list) for v in sweep.values()):
                problems.append(Problem("a sweep maps NODE.FIELD to a list of values", file=spec.file, field="sweeps"))
                continue
            keys = list(sweep)
            for values in itertools.product(*(sweep[k] for k in keys)):
                setting = dict(zip(keys, values))
                edits.append({"name": ",".join(f"{k.split('.')[-1]}={v}" for k, v in setting.items()), "set": setting})
        for index, edit in enumerate(edits):
            if not isinstance(edit, Mapping):
                problems.append(Problem("a variant must be a mapping", file=spec.file, field=f"variants[{index}]"))
                continue
            raw = base.copy()
            name = str(edit.get("name") or f"variant{index + 1}")
            try:
                changes = apply_edits(raw, edit, registry, f"{spec.file}: variant '{name}'", base_dir)
            except GraphError as exc:
                problems.extend(exc.problems)
                continue
            add(name, raw, changes)
    names = [v.name for v in variants]
    for name in sorted({n for n in names if names.count(n) > 1}):
        problems.append(Problem(f"two variants are called '{name}'", file=spec.file, field="name"))
    # each variant's outputs go to a folder of its name: names apart that a path cannot hold apart would share one
    folders = {n: safe_component(n) for n in names}
    for folder in sorted(set(folders.values())):
        sharing = sorted(n for n, f in folders.items() if f == folder)
        if len(sharing) > 1:
            problems.append(
                Problem(
                    f"variants {' and '.join(quote(n) for n in sharing)} would write to one folder, '{folder}': name them apart "
                    "in letters, digits or -_.=,+",
                    file=spec.file,
                    field="name",
                )
            )
    if problems:
        raise GraphError(problems)
    return variants
