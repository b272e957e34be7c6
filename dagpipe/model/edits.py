"""Editing a graph as written (a :class:`~dagpipe.model.raw.RawGraph`): setting config fields and
stages (``--set``, ``--stage``, ``Graph.with_set``), dropping a node with its consumers rewired
(``drop:``), inserting one after another (``after:``). Graph files, the command line and the
notebook methods of :class:`~dagpipe.model.graph.Graph` all edit through these."""

from __future__ import annotations

import copy
import os
from pathlib import Path
from typing import Any, Mapping

from dagpipe.errors import GraphError, Problem, quote
from dagpipe.model.primitives import Stage, file_fields
from dagpipe.model.raw import RawGraph, RawNode, Ref, did_you_mean, outputs_of_type, parse_ref, resolve_output
from dagpipe.model.yamlsafe import YamlProblem, safe_load

__all__ = ["COMMAND_LINE", "STAGE_FIELD", "apply_overrides", "drop_node", "insert_after", "parse_overrides", "replace_stage", "set_config"]

COMMAND_LINE = "--set"


def _resolve_paths(node: RawNode, stage: Stage | None, values: Mapping[str, Any], base: Path) -> None:
    if stage is None:
        return
    for name in file_fields(stage.config):
        value = values.get(name)
        if isinstance(value, str) and value and not os.path.isabs(value) and "://" not in value:
            node.config[name] = os.path.abspath(base / value)  # the path as given: a link is not resolved away from messages


def set_config(
    raw: RawGraph,
    node_id: str,
    values: Mapping[str, Any],
    *,
    source: str,
    base_dir: Path,
    registry: Mapping[str, Stage],
) -> None:
    """Merge ``values`` into a node's config, resolving file fields from ``base_dir`` (paths may be ``os.PathLike``)."""
    node = raw.nodes[node_id]
    values = {key: os.fspath(value) if isinstance(value, os.PathLike) else value for key, value in values.items()}
    for key, value in values.items():
        node.config[key] = value
        node.config_files[key] = source
    _resolve_paths(node, registry.get(node.stage or ""), values, base_dir)


def _node_ports(raw: RawGraph, registry: Mapping[str, Stage], node_id: str) -> Stage | None:
    return registry.get(raw.nodes[node_id].stage or "")


def _consumers(raw: RawGraph, node_id: str) -> list[tuple[RawNode, str, Ref]]:
    found = []
    for node in raw.nodes.values():
        for port, text in node.inputs.items():
            ref = parse_ref(text)
            if ref is not None and ref.node == node_id:
                found.append((node, port, ref))
    return found


def _descendants(raw: RawGraph, node_id: str) -> set[str]:
    from dagpipe.model import dag  # lazy, for start-up: networkx

    edges = ((ref.node, node.id) for node in raw.nodes.values() for text in node.inputs.values() if (ref := parse_ref(text)) is not None)
    return dag.descendants(dag.wiring(raw.nodes, edges), node_id)


def _sources_of(raw: RawGraph, registry: Mapping[str, Stage], node_id: str, port: str) -> list[str]:
    """Every ``node`` or ``node.output`` that could feed ``port`` of ``node_id`` without a cycle."""
    stage = _node_ports(raw, registry, node_id)
    if stage is None or port not in stage.inputs:
        return []
    stages = {other: found for other in raw.nodes if (found := _node_ports(raw, registry, other)) is not None}
    return outputs_of_type(stages, stage.inputs[port].type, exclude=_descendants(raw, node_id) | {node_id})


def replace_stage(
    raw: RawGraph,
    node_id: str,
    stage_name: str,
    registry: Mapping[str, Stage],
    *,
    source: str,
    base_dir: Path,
    config: Mapping[str, Any] | None = None,
) -> None:
    """Give a node another stage.

    Its config starts afresh (``config``, when given); the inputs whose
    ports the new stage also has are kept, and a required input left
    unconnected is wired to the one output in the graph of its type, when
    there is exactly one (otherwise validation names the candidates).
    """
    node = raw.nodes[node_id]
    node.stage, node.config, node.config_files, node.stage_file = stage_name, {}, {}, source
    stage = registry.get(stage_name)
    if stage is None:
        return  # validation reports the unknown stage, with a did-you-mean
    node.inputs = {p: t for p, t in node.inputs.items() if p in stage.inputs}
    node.previous = {p: t for p, t in node.previous.items() if p in stage.inputs}
    for port, spec in stage.inputs.items():
        if port not in node.inputs and not spec.optional:
            candidates = _sources_of(raw, registry, node_id, port)
            if len(candidates) == 1:
                node.inputs[port] = candidates[0]
    if config:
        set_config(raw, node_id, config, source=source, base_dir=base_dir, registry=registry)


def drop_node(raw: RawGraph, node_id: str, registry: Mapping[str, Stage], *, file: str | None) -> list[Problem]:
    """Remove a node; each consumer is rewired to the dropped node's input of the same type.

    A dropped output of the graph is replaced by the node its input came
    from when that input has the type of its only output (dropping a
    filter keeps its input as the output).
    """
    if node_id not in raw.nodes:
        return [Problem(f"cannot drop unknown node{did_you_mean(node_id, raw.nodes)}", file=file, node=node_id, field="drop")]
    dropped = raw.nodes[node_id]
    stage = _node_ports(raw, registry, node_id)
    successor = None
    if stage is not None and len(stage.outputs) == 1:
        main = _through_port(stage, dropped.inputs, next(iter(stage.outputs.values())).type)
        source = parse_ref(dropped.inputs[main]) if main else None
        successor = source.node if source else None
    problems = []
    for consumer, port, ref in _consumers(raw, node_id):
        if stage is None:
            problems.append(Problem(f"cannot drop: its stage '{dropped.stage}' is unknown", file=file, node=node_id, field="drop"))
            break
        output = resolve_output(ref, stage)
        wanted = stage.outputs[output].type if output else None
        through = _through_port(stage, dropped.inputs, wanted) if wanted is not None else None
        replacement = dropped.inputs[through] if through else None
        if replacement is None:
            label = wanted.type_name if wanted else "its output"
            problems.append(
                Problem(
                    f"cannot drop: consumer '{consumer.id}' input '{port}' needs {label} and '{node_id}' has no input of that type to rewire to",
                    file=file,
                    node=node_id,
                    field="drop",
                )
            )
            continue
        consumer.inputs[port] = replacement
    del raw.nodes[node_id]
    if raw.metrics == node_id:
        raw.metrics = None
    if raw.outputs is not None:
        kept = [successor if n == node_id else n for n in raw.outputs]
        raw.outputs = [n for i, n in enumerate(kept) if n is not None and n not in kept[:i]]
    return problems


def _through_port(stage: Stage, inputs: Mapping[str, str], wanted: type) -> str | None:
    """The connected input of ``stage`` that data of type ``wanted`` flows through: of the ports of
    that type, the first required one in the stage's signature, else the first optional one.

    A filter's side inputs (an optional reference of the same type, as
    adaptive_bilateral's ``entering``) must never be taken for the data it
    filters, whatever order a graph file writes its inputs in.
    """
    ports = [p for p, spec in stage.inputs.items() if p in inputs and parse_ref(inputs[p]) and issubclass(spec.type, wanted)]
    ports.sort(key=lambda p: stage.inputs[p].optional)
    return ports[0] if ports else None


def insert_after(
    raw: RawGraph,
    node_id: str,
    anchor: str,
    registry: Mapping[str, Stage],
    *,
    file: str | None,
    keep: frozenset[tuple[str, str]] = frozenset(),
) -> list[Problem]:
    """Wire ``node_id`` after ``anchor``: it takes the anchor's output, the anchor's consumers take its output.

    Consumer inputs named in ``keep`` as ``(node, port)`` stay wired to the
    anchor: a file that writes an input explicitly means that wiring. So do
    the inputs a stage pins (:attr:`Port.pinned`).
    """
    if anchor not in raw.nodes:
        return [Problem(f"'after' names an unknown node{did_you_mean(anchor, raw.nodes)}", file=file, node=node_id, field="after")]
    new = raw.nodes[node_id]
    stage = _node_ports(raw, registry, node_id)
    anchor_stage = _node_ports(raw, registry, anchor)
    if stage is None or anchor_stage is None or len(stage.outputs) != 1:
        return [Problem("'after' needs known stages and a new node with exactly one output", file=file, node=node_id, field="after")]
    out_type = next(iter(stage.outputs.values())).type
    for name, offered in anchor_stage.outputs.items():
        free = [p for p, spec in stage.inputs.items() if p not in new.inputs and issubclass(offered.type, spec.type)]
        free.sort(key=lambda p: stage.inputs[p].optional)  # the filtered data, not a side input (see _through_port)
        if free:
            new.inputs[free[0]] = anchor if len(anchor_stage.outputs) == 1 else f"{anchor}.{name}"
            break
    else:
        return [Problem(f"no input of stage '{stage.name}' takes an output of '{anchor}'", file=file, node=node_id, field="after")]
    consumers = [c for c in _consumers(raw, anchor) if c[0].id != node_id]
    rewired = 0
    for consumer, port, ref in consumers:
        if (consumer.id, port) in keep:
            continue
        consumer_stage = registry.get(consumer.stage or "")
        if consumer_stage is None or port not in consumer_stage.inputs or consumer_stage.inputs[port].pinned:
            continue
        if issubclass(out_type, consumer_stage.inputs[port].type):
            output = resolve_output(ref, anchor_stage)
            if output is not None and issubclass(anchor_stage.outputs[output].type, out_type):
                consumer.inputs[port] = node_id
                rewired += 1
    if consumers and not rewired:
        # inserted into a chain that takes nothing from it: it would run and change nothing, without a word
        return [
            Problem(
                f"no consumer of '{anchor}' takes this node's output (its inputs from '{anchor}' are pinned, written in "
                "this file, or of another type): wire the node's consumers explicitly",
                file=file,
                node=node_id,
                field="after",
            )
        ]
    return []


STAGE_FIELD = "stage"


def parse_overrides(items: list[str], stages: list[str] | None = None) -> dict[str, Any]:
    """``["node.field=value", ...]`` to a dict; values parsed as YAML scalars or lists.

    ``stages`` are ``"node=stage"`` items (``--stage``): the same as
    ``node.stage=stage``, which gives the node another stage.
    """
    overrides: dict[str, Any] = {}
    problems = []
    for item in stages or []:
        node_id, sep, name = item.partition("=")
        if not sep or not node_id.strip() or not name.strip():
            problems.append(Problem(f"expected NODE=STAGE, got {quote(item)}", file="--stage"))
            continue
        overrides[f"{node_id.strip()}.{STAGE_FIELD}"] = name.strip()
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or "." not in key:
            problems.append(Problem(f"expected NODE.FIELD=VALUE, got {quote(item)}", file=COMMAND_LINE))
            continue
        try:
            overrides[key.strip()] = safe_load(text) if text.strip() else ""
        except YamlProblem as exc:
            problems.append(Problem(f"cannot parse value {quote(text)}: {exc}", file=COMMAND_LINE, field=key))
    if problems:
        raise GraphError(problems)
    return overrides


def apply_overrides(raw: RawGraph, overrides: Mapping[str, Any], registry: Mapping[str, Stage], *, source: str = COMMAND_LINE) -> None:
    """Set ``{"node.field": value}`` (``node.field.sub`` sets inside a mapping field).

    ``{"node.stage": name}`` gives the node another stage (see
    :func:`replace_stage`); stages are replaced before any field is set,
    so the fields set belong to the new stage whatever the order.
    """
    problems = []
    items = sorted(overrides.items(), key=lambda item: item[0].partition(".")[2] != STAGE_FIELD)
    for key, value in items:
        node_id, _, path = key.partition(".")
        if node_id not in raw.nodes:
            problems.append(Problem(f"unknown node{did_you_mean(node_id, raw.nodes)}", file=source, node=node_id, field=path or None))
            continue
        if not path:
            problems.append(Problem("name a field: NODE.FIELD=VALUE", file=source, node=node_id))
            continue
        if path == STAGE_FIELD:
            if not isinstance(value, str) or not value:
                problems.append(Problem(f"a stage name is expected, got {quote(value)}", file=source, node=node_id, field=STAGE_FIELD))
            elif value != raw.nodes[node_id].stage:
                chosen_by = "--stage" if source == COMMAND_LINE else source
                replace_stage(raw, node_id, value, registry, source=chosen_by, base_dir=Path.cwd())
            continue
        head, *rest = path.split(".")
        if rest:
            node = raw.nodes[node_id]
            current = node.config.get(head)
            if current is None:
                stage = registry.get(node.stage or "")
                field_info = stage.config.model_fields.get(head) if stage is not None else None
                current = field_info.get_default(call_default_factory=True) if field_info is not None else None
            try:
                value = _set_within(copy.deepcopy(current), rest, value)
            except (KeyError, IndexError, TypeError) as exc:
                problems.append(Problem(str(exc.args[0]) if exc.args else str(exc), file=source, node=node_id, field=path))
                continue
        set_config(raw, node_id, {head: value}, source=source, base_dir=Path.cwd(), registry=registry)
    if problems:
        raise GraphError(problems)


def _set_within(container: Any, parts: list[str], value: Any) -> Any:
    """``container`` with the item at ``parts`` (mapping keys or list indices) set to ``value``.

    Raises TypeError, KeyError or IndexError with a message for a part that
    does not name an item: a scalar has none, a list takes indices in range.
    """
    if container is None:
        container = {}
    head, *rest = parts
    if isinstance(container, dict):
        container[head] = _set_within(container.get(head), rest, value) if rest else value
        return container
    if isinstance(container, (list, tuple)):
        items = list(container)
        if not head.lstrip("-").isdigit() or not -len(items) <= int(head) < len(items):
            raise IndexError(f"{quote(head)} is not an index of this list of {len(items)} items (0 to {len(items) - 1})")
        index = int(head)
        items[index] = _set_within(items[index], rest, value) if rest else value
        return items
    raise TypeError(f"the field holds a {type(container).__name__}, which has no item {quote(head)}: set the whole field")
