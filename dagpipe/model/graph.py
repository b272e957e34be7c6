"""The graph model: frozen nodes and graphs, built and validated from raw specs.

Users get a :class:`Graph` (frozen, with :class:`Node` values) from
:func:`dagpipe.load_graph`. :class:`RawGraph` is the editable form that
loading, composition and ablation work on; :func:`build_graph` turns it into
a :class:`Graph`, reporting every problem at once.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import TYPE_CHECKING, Any, Callable, Iterable, Mapping

from pydantic import ValidationError

if TYPE_CHECKING:
    import networkx

from html import escape
from pathlib import Path

from dagpipe.errors import GraphError, InputError, Problem, quote
from dagpipe.model.data import Data
from dagpipe.model.edits import apply_overrides, drop_node, insert_after, set_config
from dagpipe.model.primitives import Config, Stage
from dagpipe.model.raw import NODE_ID, RawGraph, RawNode, Ref, did_you_mean, outputs_of_type, parse_ref, resolve_output
from dagpipe.model.registry import registry as default_registry
from dagpipe.model.units import declared_changes, resolve_units, split_pinned

__all__ = [
    "Ref",
    "Node",
    "Graph",
    "RawNode",
    "RawGraph",
    "build_graph",
    "node_inputs",
    "node_records",
    "outputs_of_type",
    "parse_ref",
    "resolve_output",
    "did_you_mean",
]


@dataclass(frozen=True)
class Node:
    id: str
    stage: Stage
    config: Config
    inputs: Mapping[str, Ref]
    file: str | None = None
    sources: Mapping[str, str] = field(default_factory=dict)  # config field -> the file (or --set) that gave it
    # port -> an output of the previous frame of a dataset (None in the first frame, and in a graph of one frame)
    previous: Mapping[str, Ref] = field(default_factory=dict)
    # unit conversion (dagpipe.model.units): the config as written where a conversion changed it (``config`` holds the
    # values the stage gets), the fields written in the data's own unit, the factors used, and why a
    # conversion is not known yet (the node must not run then)
    declared: Config | None = None
    pinned: frozenset[str] = frozenset()
    scales: Mapping[str, float] = field(default_factory=dict)
    unresolved: str | None = None
    provides: Mapping[str, float] = field(default_factory=dict)  # the factors this node gave the graph

    @property
    def config_json(self) -> dict[str, Any]:
        return self.config.model_dump(mode="json")

    def source_of(self, field_name: str | None, file: str | None = None) -> str | None:
        """Where the config value an error is about came from: the field's source, else the source
        of the field whose value is ``file``, else the file that defines the node."""
        head = (field_name or "").split(".")[0]
        if head in self.sources:
            return self.sources[head]
        if file is not None:
            for name, value in self.config:
                if isinstance(value, str) and value == file and name in self.sources:
                    return self.sources[name]
        return self.file

    def locate(self, exc: InputError, graph_file: str | None) -> InputError:
        """``exc`` located at this node and the source of what it is about (see :meth:`source_of`)."""
        return exc.located(node=self.id, graph=self.source_of(exc.field, exc.file) or graph_file)

    def __reduce__(self) -> tuple[Any, ...]:
        # a read-only mapping does not pickle; nodes travel to worker processes
        return (
            _node,
            (
                self.id,
                self.stage,
                self.config,
                dict(self.inputs),
                self.file,
                dict(self.sources),
                dict(self.previous),
                self.declared,
                self.pinned,
                dict(self.scales),
                self.unresolved,
                dict(self.provides),
            ),
        )


def _node(
    id: str,
    stage: Stage,
    config: Config,
    inputs: dict[str, Ref],
    file: str | None,
    sources: dict[str, str],
    previous: dict[str, Ref],
    declared: Config | None,
    pinned: frozenset[str],
    scales: dict[str, float],
    unresolved: str | None,
    provides: dict[str, float],
) -> Node:
    return Node(
        id,
        stage,
        config,
        MappingProxyType(inputs),
        file,
        MappingProxyType(sources),
        MappingProxyType(previous),
        declared,
        pinned,
        MappingProxyType(scales),
        unresolved,
        MappingProxyType(provides),
    )


@dataclass(frozen=True)
class Graph:
    """A validated graph: nodes in file order, edges as :class:`Ref` values."""

    name: str
    file: str | None
    nodes: Mapping[str, Node]
    outputs: tuple[str, ...]
    description: str = ""
    raw: RawGraph | None = field(default=None, repr=False, compare=False)
    metrics: str | None = None  # the node whose output's summary() is the run's metrics (None: no such node)

    def as_json(self) -> dict[str, Any]:
        """The graph as data: its nodes (stage, inputs, full config, defining file) and outputs."""
        return {
            "name": self.name,
            "file": self.file,
            "description": self.description,
            "outputs": list(self.outputs),
            "metrics": self.metrics,
            "nodes": [
                {
                    "id": node.id,
                    "stage": node.stage.name,
                    "inputs": {port: str(ref) for port, ref in node.inputs.items()},
                    **({"previous": {port: str(ref) for port, ref in node.previous.items()}} if node.previous else {}),
                    "config": node.config_json,
                    "file": node.file,
                }
                for node in self.nodes.values()
            ],
        }

    def digraph(self, *, previous: bool = False) -> "networkx.DiGraph":
        """The graph's wiring as a networkx DiGraph (node ids, edges source -> consumer); ``previous``: with
        the edges from the frame before (``previous:``) too, which may close a loop across frames."""
        from dagpipe.model import dag  # lazy, for start-up: networkx

        return dag.wiring(
            self.nodes,
            (
                (ref.node, node.id)
                for node in self.nodes.values()
                for ref in (*node.inputs.values(), *(node.previous.values() if previous else ()))
            ),
        )

    @property
    def takes_previous(self) -> bool:
        """Whether a node takes outputs of the frame before (``previous:``): its frames form a chain."""
        return any(node.previous for node in self.nodes.values())

    def ancestors(self, node_id: str) -> set[str]:
        """The nodes ``node_id`` needs, in its frame and (through ``previous``) in the frame before."""
        from dagpipe.model import dag  # lazy, for start-up: networkx

        return dag.ancestors(self.digraph(previous=True), node_id)

    def without(self, nodes: Iterable[str]) -> "Graph":
        """The graph less ``nodes`` and every node that needs them (a run that leaves figures out).

        Raises :class:`GraphError` for a name that is no node of the graph.
        """
        nodes = list(nodes)
        unknown = [n for n in nodes if n not in self.nodes]
        if unknown:
            raise GraphError([Problem(f"unknown node to skip{did_you_mean(n, self.nodes)}", file="--skip", node=n) for n in unknown])
        from dagpipe.model import dag  # lazy, for start-up: networkx

        wiring = self.digraph(previous=True)  # a node fed by a removed one from the frame before goes too
        removed = set(nodes).union(*(dag.descendants(wiring, n) for n in nodes))
        if not removed:
            return self
        kept = {k: v for k, v in self.nodes.items() if k not in removed}
        raw = None
        if self.raw is not None:  # the editable form follows, so later edits do not bring the nodes back
            raw = self.raw.copy()
            raw.nodes = {k: v for k, v in raw.nodes.items() if k not in removed}
            if raw.outputs is not None:
                raw.outputs = [o for o in raw.outputs if o not in removed]
            if raw.metrics in removed:
                raw.metrics = None
        return dataclasses.replace(
            self,
            nodes=MappingProxyType(kept),
            outputs=tuple(o for o in self.outputs if o not in removed),
            raw=raw,
            metrics=None if self.metrics in removed else self.metrics,
        )

    # Editing without files, for notebooks: each returns a new, validated graph.

    def with_set(self, overrides: Mapping[str, Any], *, registry: Mapping[str, Stage] | None = None) -> "Graph":
        """The graph with ``{"node.field": value}`` set, as ``--set`` does (``"node.stage"`` gives a
        node another stage, as ``--stage`` does)."""
        _expect(overrides, Mapping, "with_set", "a mapping of 'node.field' to values")
        if not all(isinstance(k, str) for k in overrides):
            raise GraphError(Problem("the keys are 'node.field' strings", file="with_set"))
        return self._edited(lambda raw, stages: apply_overrides(raw, overrides, stages, source="with_set"), registry)

    def drop(self, *nodes: str, registry: Mapping[str, Stage] | None = None) -> "Graph":
        """The graph less ``nodes``, their consumers rewired to their inputs (as ``drop:`` in a file;
        compare :meth:`without`, which leaves out what needs them)."""
        for node_id in nodes:
            _expect(node_id, str, "drop", "node ids, each a string")

        def edit(raw: RawGraph, stages: Mapping[str, Stage]) -> None:
            problems = [p for n in nodes for p in drop_node(raw, n, stages, file="drop")]
            if problems:
                raise GraphError(problems)

        return self._edited(edit, registry)

    def insert(
        self,
        node_id: str,
        stage: str,
        *,
        after: str,
        config: Mapping[str, Any] | None = None,
        inputs: Mapping[str, str] | None = None,
        registry: Mapping[str, Stage] | None = None,
    ) -> "Graph":
        """The graph with a new node of ``stage`` wired after ``after`` (as ``after:`` in a file): it
        takes that node's output and that node's consumers take its output. ``inputs`` wires its
        other ports (``{"stereo": "stereo.pair"}``), as ``inputs:`` beside ``after:`` in a file."""
        for value, what in ((node_id, "node_id"), (stage, "stage"), (after, "after")):
            _expect(value, str, "insert", f"{what} as a string")
        _expect(config or {}, Mapping, "insert", "config as a mapping of field to value")
        _expect(inputs or {}, Mapping, "insert", "inputs as a mapping of port to 'node' or 'node.output'")

        def edit(raw: RawGraph, stages: Mapping[str, Stage]) -> None:
            if node_id in raw.nodes:
                raise GraphError(Problem("the graph already has a node of this id", file="insert", node=node_id))
            raw.nodes[node_id] = RawNode(node_id, stage, inputs={str(k): v for k, v in (inputs or {}).items()}, file="insert")
            set_config(raw, node_id, config or {}, source="insert", base_dir=Path.cwd(), registry=stages)
            problems = insert_after(raw, node_id, after, stages, file="insert")
            if problems:
                raise GraphError(problems)

        return self._edited(edit, registry)

    def _edited(self, edit: Callable[[RawGraph, Mapping[str, Stage]], None], registry: Mapping[str, Stage] | None) -> "Graph":
        if self.raw is None:
            raise GraphError(Problem("this graph was built without its editable form; load it with dagpipe.load_graph", file=self.file))
        if registry is None:
            registry = default_registry()
        raw = self.raw.copy()
        edit(raw, registry)
        return build_graph(raw, registry)

    def __repr__(self) -> str:
        width = max((len(n) for n in self.nodes), default=0)
        lines = [
            f"<Graph '{self.name}'{f' from {self.file}' if self.file else ''}: {len(self.nodes)} nodes, outputs {', '.join(self.outputs)}>"
        ]
        for node in self.nodes.values():
            inputs = ", ".join(f"{p}={r}" for p, r in node.inputs.items())
            lines.append(f"  {node.id:<{width}}  {node.stage.name}({inputs})")
        return "\n".join(lines)

    def _repr_html_(self) -> str:

        rows = "".join(
            f"<tr><td><b>{escape(n.id)}</b></td><td>{escape(n.stage.name)}</td>"
            f"<td>{escape(', '.join(f'{p} ← {r}' for p, r in n.inputs.items()))}</td>"
            f"<td><code>{escape(', '.join(f'{k}={v!r}' for k, v in n.config if k in n.sources))}</code></td></tr>"
            for n in self.nodes.values()
        )
        head = f"<p><b>Graph '{escape(self.name)}'</b>{escape(f' from {self.file}' if self.file else '')}: {len(self.nodes)} nodes</p>"
        return f"{head}<table><tr><th>node</th><th>stage</th><th>inputs</th><th>config set</th></tr>{rows}</table>"

    def order(self, targets: Iterable[str] | None = None) -> list[str]:
        """Topological order of ``targets`` and what they need (all nodes by default).

        Of the nodes whose inputs are made, the first in file order comes
        next, so the order is stable from run to run.
        """
        from dagpipe.model import dag  # lazy, for start-up: networkx

        if targets is None:
            return dag.stable_order(self.digraph())
        wired = self.digraph(previous=True)  # once for every target, not once each
        needed = set(targets).union(*(dag.ancestors(wired, target) for target in targets))
        kept = [n for n in self.nodes if n in needed]  # in file order: a subgraph view would list a set's order
        return dag.stable_order(dag.wiring(kept, ((ref.node, n) for n in kept for ref in self.nodes[n].inputs.values())))


def _expect(value: Any, kind: type, where: str, what: str) -> None:
    if not isinstance(value, kind):
        raise GraphError(Problem(f"expected {what}, got {type(value).__name__} {quote(value)}", file=where))


def alternatives(stage: Stage, registry: Mapping[str, Stage]) -> list[Stage]:
    """Stages that could take ``stage``'s place: its outputs (of related types; more are fine), and like it
    either transforming a value of an output's type or making one from other inputs."""

    def related(a: type, b: type) -> bool:
        return issubclass(a, b) or issubclass(b, a)

    def transforms(candidate: Stage) -> bool:
        return any(related(i.type, o.type) for i in candidate.inputs.values() for o in candidate.outputs.values())

    return [
        other
        for other in registry.values()
        if other.name != stage.name
        and stage.outputs.keys() <= other.outputs.keys()
        and all(related(other.outputs[n].type, stage.outputs[n].type) for n in stage.outputs)
        and transforms(other) == transforms(stage)
    ]


def _replace_hint(node_id: str, names: list[str]) -> str:
    example = names[0] if len(names) == 1 else "STAGE"
    return f"give node '{node_id}' another stage (--stage {node_id}={example}, or 'stage: {example}' in a graph file)"


def _config_problems(node: RawNode, stage: Stage, file: str | None, registry: Mapping[str, Stage]) -> list[Problem]:
    try:
        stage.config.model_validate(split_pinned(stage.config, node.config)[0])
    except ValidationError as exc:
        problems = []
        for error in exc.errors():
            loc = ".".join(str(p) for p in error["loc"]) or None
            where = node.config_files.get(str(error["loc"][0]) if error["loc"] else "", file)
            if error["type"] == "extra_forbidden":
                name = str(error["loc"][-1])
                hint = did_you_mean(name, stage.config.model_fields)
                owners = [s.name for s in alternatives(stage, registry) if name in s.config.model_fields]
                if not hint and owners:
                    hint = f"; it is a field of stage {', '.join(repr(o) for o in owners)}: {_replace_hint(node.id, owners)}"
                message = f"unknown field for stage '{stage.name}'{hint}"
            elif not error["loc"]:  # a check across fields: the command line if it set one, else the one other source
                others = sorted(set(node.config_files.values()) - {file})
                command_line = [o for o in others if o.startswith("--")]
                where = command_line[0] if command_line else others[0] if len(others) == 1 else file
                message = error["msg"]
            else:
                message = f"invalid value {quote(error.get('input'))}: {error['msg']}"
            problems.append(Problem(message, file=where, node=node.id, field=loc))
        return problems
    return []


def _wire(
    node: RawNode,
    stage: Stage | None,
    port: str,
    text: Any,
    where: str,
    file: str | None,
    raw: RawGraph,
    stages: Mapping[str, Stage],
    registry: Mapping[str, Stage],
    problems: list[Problem],
) -> Ref | None:
    """The edge ``text`` wires into ``port``, checked (None, with the problem added, when it is wrong)."""
    if stage is not None and port not in stage.inputs:
        hint = did_you_mean(port, stage.inputs)
        problems.append(Problem(f"unknown input port for stage '{stage.name}'{hint}", file=file, node=node.id, field=where))
        return None
    ref = parse_ref(text)
    if ref is None:
        problems.append(Problem(f"input must be 'node' or 'node.output', got {quote(text)}", file=file, node=node.id, field=where))
        return None
    if ref.node not in raw.nodes:
        hint = did_you_mean(ref.node, raw.nodes)
        problems.append(Problem(f"missing input: no node '{ref.node}'{hint}", file=file, node=node.id, field=where))
        return None
    source = stages.get(ref.node)
    if source is None:
        return ref
    output = resolve_output(ref, source)
    if output is None:
        if ref.output is None:
            message = f"node '{ref.node}' has several outputs {sorted(source.outputs)}: name one as '{ref.node}.OUTPUT'"
        else:
            message = f"unknown port: node '{ref.node}' has no output '{ref.output}'{did_you_mean(ref.output, source.outputs)}"
        problems.append(Problem(message, file=file, node=node.id, field=where))
        return None
    ref = Ref(ref.node, output)
    if stage is not None:
        produced = source.outputs[output].type
        expected = stage.inputs[port].type
        if not issubclass(produced, expected):
            others = [
                s.name for s in alternatives(stage, registry) if s.inputs.get(port) is None or issubclass(produced, s.inputs[port].type)
            ]
            hint = f"; stages that could take its place: {', '.join(others)}: {_replace_hint(node.id, others)}" if others else ""
            problems.append(
                Problem(
                    f"type mismatch: '{ref}' gives {produced.type_name}, input '{port}' of stage "
                    f"'{stage.name}' takes {expected.type_name}{hint}",
                    file=file,
                    node=node.id,
                    field=where,
                )
            )
    return ref


def build_graph(raw: RawGraph, registry: Mapping[str, Stage]) -> Graph:
    """Validate ``raw`` against ``registry``; raise :class:`GraphError` listing every problem.

    The graph keeps ``raw`` as its editable form (the Python API's edits
    copy it first): the caller hands it over and must not change it after.
    """
    problems: list[Problem] = []
    stages: dict[str, Stage] = {}
    if not raw.nodes:
        problems.append(
            Problem("the graph has no nodes: give 'nodes' (or 'extends' a graph file that has some)", file=raw.file, field="nodes")
        )
    for node in raw.nodes.values():
        file = node.file or raw.file
        stage_file = node.stage_file or file  # also where a required field the stage needs was not given
        if not NODE_ID.match(node.id):
            problems.append(
                Problem("node ids must be identifiers (letters, digits, '_') of at most 64 characters", file=file, node=node.id)
            )
        if node.stage is None:
            problems.append(Problem("no stage given", file=file, node=node.id, field="stage"))
        elif node.stage not in registry:
            hint = did_you_mean(node.stage, registry)
            problems.append(Problem(f"unknown stage {quote(node.stage)}{hint}", file=stage_file, node=node.id, field="stage"))
        else:
            stages[node.id] = registry[node.stage]
            problems += _config_problems(node, stages[node.id], stage_file, registry)

    edges: dict[str, dict[str, Ref]] = {}
    carried: dict[str, dict[str, Ref]] = {}
    for node in raw.nodes.values():
        file = node.file or raw.file
        stage = stages.get(node.id)
        wired: dict[str, Ref] = {}
        for port, text in node.inputs.items():
            ref = _wire(node, stage, port, text, f"inputs.{port}", file, raw, stages, registry, problems)
            if ref is not None:
                wired[port] = ref
        carried[node.id] = {}
        for port, text in node.previous.items():
            where = f"previous.{port}"
            if stage is not None and port in stage.inputs and not stage.inputs[port].optional:
                problems.append(
                    Problem(
                        f"input '{port}' of stage '{stage.name}' is required, but the first frame has no previous frame: "
                        "only an optional port can take an output of the previous frame",
                        file=file,
                        node=node.id,
                        field=where,
                    )
                )
                continue
            if port in node.inputs:
                problems.append(
                    Problem("this port is wired in 'inputs' too: a port takes one output", file=file, node=node.id, field=where)
                )
                continue
            ref = _wire(node, stage, port, text, where, file, raw, stages, registry, problems)
            if ref is not None:
                carried[node.id][port] = ref
        if stage is not None:
            for port, spec in stage.inputs.items():
                if port not in node.inputs and port not in node.previous and not spec.optional:
                    offers = outputs_of_type(stages, spec.type, exclude=[node.id])
                    hint = f"; connect one of {', '.join(offers)} (inputs: {{{port}: {offers[0]}}})" if offers else ""
                    problems.append(
                        Problem(
                            f"missing input: port '{port}' ({spec.type_label}) is not connected{hint}",
                            file=file,
                            node=node.id,
                            field=f"inputs.{port}",
                        )
                    )
        edges[node.id] = wired

    from dagpipe.model import dag  # lazy, for start-up: networkx

    cycle = dag.find_cycle(dag.wiring(raw.nodes, ((ref.node, n) for n, wired in edges.items() for ref in wired.values())))
    if cycle is not None:
        path = " -> ".join(cycle)
        problems.append(Problem(f"cycle: {path}", file=raw.nodes[cycle[0]].file or raw.file, node=cycle[0], field="inputs"))

    outputs = raw.outputs
    if outputs is None:
        consumed = {ref.node for wired in edges.values() for ref in wired.values()}
        outputs = [n for n in raw.nodes if n not in consumed]
    for name in outputs:
        if name not in raw.nodes:
            problems.append(Problem(f"unknown node in outputs{did_you_mean(name, raw.nodes)}", file=raw.file, node=name, field="outputs"))
    metrics = raw.metrics if raw.metrics is not None else ("metrics" if "metrics" in raw.nodes else None)
    if metrics is not None and metrics not in raw.nodes:
        problems.append(
            Problem(f"'metrics' names an unknown node{did_you_mean(metrics, raw.nodes)}", file=raw.file, node=metrics, field="metrics")
        )
    elif metrics is not None and raw.metrics is not None and metrics in stages:
        kinds = [p.type for p in stages[metrics].outputs.values()]
        if len(kinds) != 1 or kinds[0].summary is Data.summary:
            problems.append(
                Problem(
                    f"'metrics' names node '{metrics}', whose output has no summary (its type defines no summary()): "
                    "name the node whose output summarises a run",
                    file=raw.file,
                    node=metrics,
                    field="metrics",
                )
            )

    if problems:
        raise GraphError(problems)
    nodes = {}
    for raw_node in raw.nodes.values():
        values, pinned = split_pinned(stages[raw_node.id].config, raw_node.config)
        nodes[raw_node.id] = Node(
            id=raw_node.id,
            stage=stages[raw_node.id],
            config=stages[raw_node.id].config.model_validate(values),
            inputs=MappingProxyType(edges[raw_node.id]),
            file=raw_node.file or raw.file,
            sources=MappingProxyType(dict(raw_node.config_files)),
            previous=MappingProxyType(carried[raw_node.id]),
            pinned=pinned,
        )
    return Graph(
        name=raw.name,
        file=raw.file,
        nodes=MappingProxyType(resolve_units(nodes, raw.file)),
        outputs=tuple(outputs),
        description=raw.description,
        raw=raw,
        metrics=metrics,
    )


def node_inputs(graph: Graph, node_id: str) -> dict[str, str]:
    """Where each input port of the node comes from: ``node`` or ``node.output``, or that of the previous frame."""
    node = graph.nodes[node_id]
    wired = {port: ref.node + (f".{ref.output}" if ref.output else "") for port, ref in node.inputs.items()}
    wired.update({port: f"{ref} of the previous frame" for port, ref in node.previous.items()})
    return wired


def node_records(graph: Graph) -> dict[str, dict[str, Any]]:
    """Each node's config and inputs, as ``run.json`` records them beside its status: the config the stage
    got, and where a unit conversion changed fields (:mod:`dagpipe.model.units`), those fields as written
    (``declared``) and the factors (``scales``)."""
    records = {}
    for n, node in graph.nodes.items():
        record: dict[str, Any] = {"config": node.config_json, "inputs": node_inputs(graph, n)}
        declared = declared_changes(node)
        if declared:
            record.update(declared=declared, scales=dict(node.scales))
        if node.pinned:
            record["pinned"] = sorted(node.pinned)
        records[n] = record
    return records
