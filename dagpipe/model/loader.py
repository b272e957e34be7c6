"""Graph files (YAML) and their composition.

A graph file is data: it is read with YAML's safe loader (tags such as
``!!python/object`` are rejected) and stages come only from the registry.
Format::

    name: v6                      # optional, default: the file name
    description: ...
    extends: v4.yaml              # optional, relative to this file
    nodes:
      guided_filter:              # a node id
        stage: guided_filter      # a registered stage
        after: local_mad          # insert: wire after that node, rewire its consumers
                                  # (except inputs this file writes explicitly)
        inputs: {depth: local_mad, stereo: stereo.pair}
        config: {radius: 4}
      track_fusion:
        stage: track_fusion
        inputs: {tracks: branch_tracks}
        previous: {state: track_fusion}   # a port fed by the previous frame of a dataset
    drop: [median_smooth]         # remove nodes; consumers rewired to their input
    outputs: [point_cloud, metrics]

In a file that extends another, a node id that exists in the base updates
that node: ``config`` is merged field by field (``stage:`` with another name
replaces the stage and starts its config afresh), ``inputs`` are merged port
by port.

``previous`` wires an optional port to an output of the *previous frame* of
a dataset (:mod:`dagpipe.model.dataset`): a state that a sequence carries from
frame to frame, such as a tracker's or a filter's. In the first frame (and
in a graph of one frame) the port gets None. The node's cache key holds the
previous output's digest, so frame ``k``'s entry is keyed by frame ``k-1``'s
state and frame ``k``'s own inputs.
"""

from __future__ import annotations

import copy
import os
from pathlib import Path
from typing import Any, Mapping

from dagpipe.errors import GraphError, Problem, quote, shorten
from dagpipe.model.yamlsafe import YamlProblem, safe_load
from dagpipe.model.graph import Graph, RawGraph, RawNode, Ref, build_graph, did_you_mean, outputs_of_type, parse_ref, resolve_output
from dagpipe.model.registry import registry as default_registry
from dagpipe.model.primitives import Stage, file_fields

__all__ = [
    "load_graph",
    "load_raw",
    "apply_overrides",
    "parse_overrides",
    "drop_node",
    "insert_after",
    "replace_stage",
    "set_config",
]

TOP_KEYS = ("name", "description", "extends", "nodes", "drop", "outputs", "metrics")
NODE_KEYS = ("stage", "config", "inputs", "previous", "after")
COMMAND_LINE = "--set"


MAX_GRAPH_FILE_BYTES = 1 << 20  # a graph file is a page of YAML; anything larger is not one


def read_yaml(path: Path, file: str | None = None) -> dict[str, Any]:
    """The mapping a graph or spec file holds; ``file`` is how messages name it (default: the path)."""
    import stat

    file = str(path) if file is None else file
    try:
        info = path.stat()
        if not stat.S_ISREG(info.st_mode):
            raise GraphError(Problem("not a regular file: a graph file is a YAML file", file=file))
        if info.st_size > MAX_GRAPH_FILE_BYTES:
            raise GraphError(Problem(f"the file is {info.st_size:,} bytes, more than a graph file's {MAX_GRAPH_FILE_BYTES:,}", file=file))
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise GraphError(Problem("graph file not found", file=file)) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise GraphError(Problem(f"cannot read graph file: {exc}", file=file)) from None
    return _parse_yaml(text, file)


def _parse_yaml(text: str, file: str) -> dict[str, Any]:
    if len(text) > MAX_GRAPH_FILE_BYTES:
        raise GraphError(Problem(f"the text is {len(text):,} characters, more than a graph file's {MAX_GRAPH_FILE_BYTES:,}", file=file))
    try:
        data = safe_load(text)
    except YamlProblem as exc:
        raise GraphError(Problem(str(exc), file=file)) from None
    if data is None or data == {}:
        raise GraphError(Problem("the file is empty: a graph needs 'nodes' (or 'extends'), an ablation spec 'base' or 'include'", file=file))
    if not isinstance(data, dict):
        raise GraphError(Problem("a graph file must be a mapping with a 'nodes' key", file=file))
    return data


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
    found: set[str] = set()
    pending = [node_id]
    while pending:
        for consumer, _, _ in _consumers(raw, pending.pop()):
            if consumer.id not in found:
                found.add(consumer.id)
                pending.append(consumer.id)
    return found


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
    anchor: a file that writes an input explicitly means that wiring.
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
    for consumer, port, ref in _consumers(raw, anchor):
        if consumer.id == node_id or (consumer.id, port) in keep:
            continue
        consumer_stage = registry.get(consumer.stage or "")
        if consumer_stage is not None and port in consumer_stage.inputs and issubclass(out_type, consumer_stage.inputs[port].type):
            output = resolve_output(ref, anchor_stage)
            if output is not None and issubclass(anchor_stage.outputs[output].type, out_type):
                consumer.inputs[port] = node_id
    return []


def good_name(name: Any) -> bool:
    return isinstance(name, (str, int)) and 0 < len(str(name)) <= 100 and not {"/", "\\", "\0"} & set(str(name)) and str(name) not in (".", "..")


def _expect_mapping(value: Any, file: str, node: str | None, fieldname: str, problems: list[Problem]) -> dict[str, Any]:
    if value is None:
        return {}
    if not isinstance(value, dict):
        problems.append(Problem(f"must be a mapping, got {type(value).__name__}", file=file, node=node, field=fieldname))
        return {}
    return value


def load_raw(path: str | os.PathLike[str], registry: Mapping[str, Stage] | None = None) -> RawGraph:
    """Read a graph file and everything it extends into one :class:`RawGraph`."""
    raw, problems = _load_raw(Path(path), default_registry() if registry is None else registry, ())
    if problems:
        raise GraphError(problems)
    return raw


def _load_raw(path: Path, registry: Mapping[str, Stage], _chain: tuple[Path, ...]) -> tuple[RawGraph, list[Problem]]:
    path = path.resolve()
    file = os.path.relpath(path) if not os.path.relpath(path).startswith("..") else str(path)
    if path in _chain:
        cycle = " -> ".join(os.path.relpath(p) for p in (*_chain, path))
        raise GraphError(Problem(f"'extends' forms a cycle: {cycle}", file=file, field="extends"))
    return _compose(read_yaml(path, file), file=file, base_dir=path.parent, stem=path.stem, registry=registry, chain=(*_chain, path))


def _compose(
    data: Mapping[str, Any], *, file: str, base_dir: Path, stem: str, registry: Mapping[str, Stage], chain: tuple[Path, ...]
) -> tuple[RawGraph, list[Problem]]:
    """The graph ``data`` (read from ``file``) describes, on top of what it extends (relative to ``base_dir``)."""
    problems: list[Problem] = []
    for key in data:
        if key not in TOP_KEYS:
            problems.append(Problem(f"unknown key '{key}'{did_you_mean(str(key), TOP_KEYS)}", file=file, field=str(key)))

    extends = data.get("extends")
    if extends is not None:
        if not isinstance(extends, str):
            raise GraphError(Problem("'extends' must be a file path", file=file, field="extends"))
        try:
            base_path = (base_dir / extends).resolve()
            found = base_path.is_file()
        except OSError as exc:  # a name too long for the file system, a loop of links...
            raise GraphError(Problem(f"'extends' names no readable file ({exc.strerror}): {shorten(extends)}", file=file, field="extends")) from None
        if not found:
            raise GraphError(Problem(f"'extends' file not found: {shorten(extends)}", file=file, field="extends"))
        raw, problems_base = _load_raw(base_path, registry, chain)
        problems = problems_base + problems
    else:
        raw = RawGraph(name=stem)
    raw.file = file
    name = data.get("name", stem)
    if not good_name(name):
        problems.append(Problem(f"a graph name is a word of at most 100 characters without '/' (it names the out directory), got {quote(name)}", file=file, field="name"))
        name = stem
    raw.name = str(name)
    raw.description = str(data.get("description", raw.description if extends else "") or "")

    nodes = _expect_mapping(data.get("nodes"), file, None, "nodes", problems)
    inserts: list[tuple[str, str]] = []
    explicit: set[tuple[str, str]] = set()
    for node_id, spec in nodes.items():
        node_id = str(node_id)
        spec = _expect_mapping(spec, file, node_id, "node", problems)
        for key in spec:
            if key not in NODE_KEYS:
                problems.append(Problem(f"unknown key '{key}'{did_you_mean(str(key), NODE_KEYS)}", file=file, node=node_id, field=str(key)))
        stage_name = spec.get("stage")
        if stage_name is not None and not isinstance(stage_name, str):
            problems.append(Problem("must be a stage name", file=file, node=node_id, field="stage"))
            stage_name = None
        existing = raw.nodes.get(node_id)
        if existing is None:
            raw.nodes[node_id] = RawNode(node_id, stage_name, file=file)
        elif stage_name is not None and stage_name != existing.stage:
            replace_stage(raw, node_id, stage_name, registry, source=file, base_dir=base_dir)
        node = raw.nodes[node_id]
        node.file = file
        inputs = _expect_mapping(spec.get("inputs"), file, node_id, "inputs", problems)
        node.inputs.update({str(k): v for k, v in inputs.items()})
        explicit.update((node_id, str(k)) for k in inputs)
        previous = _expect_mapping(spec.get("previous"), file, node_id, "previous", problems)
        node.previous.update({str(k): v for k, v in previous.items()})
        config = _expect_mapping(spec.get("config"), file, node_id, "config", problems)
        set_config(raw, node_id, config, source=file, base_dir=base_dir, registry=registry)
        if spec.get("after") is not None:
            inserts.append((node_id, str(spec["after"])))
    for node_id, anchor in inserts:
        problems += insert_after(raw, node_id, anchor, registry, file=file, keep=frozenset(explicit))

    drops = data.get("drop") or []
    if not isinstance(drops, list):
        problems.append(Problem("'drop' must be a list of node ids", file=file, field="drop"))
        drops = []
    for node_id in drops:
        problems += drop_node(raw, str(node_id), registry, file=file)

    if "outputs" in data:
        outputs = data["outputs"]
        if not (isinstance(outputs, list) and all(isinstance(o, str) for o in outputs)):
            problems.append(Problem("'outputs' must be a list of node ids", file=file, field="outputs"))
        else:
            raw.outputs = list(outputs)
    if "metrics" in data:
        if isinstance(data["metrics"], str):
            raw.metrics = data["metrics"]
        else:
            problems.append(Problem("'metrics' must be the id of the node whose output summarises a run", file=file, field="metrics"))
    return raw, problems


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


def load_graph(
    source: str | os.PathLike[str] | Mapping[str, Any],
    overrides: Mapping[str, Any] | None = None,
    *,
    registry: Mapping[str, Stage] | None = None,
    base_dir: str | os.PathLike[str] | None = None,
) -> Graph:
    """Load, compose, override and validate a graph.

    ``source`` is a graph file's path, the graph as data (a mapping, as a
    file would hold it) or its YAML text (a string with a line break, that
    starts with ``{``, or has ``": "`` and names no file); relative paths in data or text (``extends``,
    input files) are taken from ``base_dir``, the working directory by
    default. ``overrides`` maps ``"node.field"`` to a value, as ``--set``
    does (``"node.stage"`` to a stage name, as ``--stage`` does). Raises
    :class:`~dagpipe.errors.GraphError` listing every problem.
    """
    registry = default_registry() if registry is None else registry
    raw, problems = _load_source(source, registry, Path(base_dir) if base_dir is not None else Path.cwd())
    if overrides:
        try:
            apply_overrides(raw, overrides, registry)
        except GraphError as exc:
            problems += exc.problems
    try:
        graph = build_graph(raw, registry)
    except GraphError as exc:
        # a node whose 'after' failed is unwired: its missing inputs are that problem, not more
        unwired = {p.node for p in problems if p.field == "after"}
        problems += [p for p in exc.problems if not (p.node in unwired and (p.field or "").startswith("inputs."))]
    if problems:
        raise GraphError(problems)
    return graph


def _load_source(source: Any, registry: Mapping[str, Stage], base_dir: Path) -> tuple[RawGraph, list[Problem]]:
    if isinstance(source, Mapping):
        data, file = dict(source), "<graph data>"
        if not data:
            raise GraphError(Problem("the graph is empty: it needs 'nodes' (or 'extends')", file=file))
    elif isinstance(source, str) and ("\n" in source or source.lstrip().startswith("{") or (": " in source and not os.path.exists(source))):
        file = "<graph text>"
        data = _parse_yaml(source, file)
    elif isinstance(source, (str, os.PathLike)):
        return _load_raw(Path(source), registry, ())
    else:
        raise GraphError(Problem(f"a graph is a file path, a mapping or YAML text, got {type(source).__name__}"))
    if not all(isinstance(key, str) for key in data):
        raise GraphError(Problem("the keys of a graph are strings", file=file))
    return _compose(data, file=file, base_dir=base_dir.resolve(), stem=str(data.get("name") or "graph"), registry=registry, chain=())
