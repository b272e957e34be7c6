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

import os
import stat
from pathlib import Path
from typing import Any, Mapping

from dagpipe.errors import GraphError, Problem, quote, shorten
from dagpipe.model.edits import apply_overrides, drop_node, insert_after, replace_stage, set_config
from dagpipe.model.graph import Graph, build_graph
from dagpipe.model.primitives import Stage
from dagpipe.model.raw import RawGraph, RawNode, did_you_mean, good_name
from dagpipe.model.registry import registry as default_registry
from dagpipe.model.yamlsafe import YamlProblem, safe_load

__all__ = ["load_graph", "load_raw", "read_yaml"]

TOP_KEYS = ("name", "description", "extends", "nodes", "drop", "outputs", "metrics")
NODE_KEYS = ("stage", "config", "inputs", "previous", "after")


MAX_GRAPH_FILE_BYTES = 1 << 20  # a graph file is a page of YAML; anything larger is not one


def read_yaml(path: Path, file: str | None = None) -> dict[str, Any]:
    """The mapping a graph or spec file holds; ``file`` is how messages name it (default: the path)."""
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
        raise GraphError(
            Problem("the file is empty: a graph needs 'nodes' (or 'extends'), an ablation spec 'base' or 'include'", file=file)
        )
    if not isinstance(data, dict):
        raise GraphError(Problem("a graph file must be a mapping with a 'nodes' key", file=file))
    return data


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
            raise GraphError(
                Problem(f"'extends' names no readable file ({exc.strerror}): {shorten(extends)}", file=file, field="extends")
            ) from None
        if not found:
            raise GraphError(Problem(f"'extends' file not found: {shorten(extends)}", file=file, field="extends"))
        raw, problems_base = _load_raw(base_path, registry, chain)
        problems = problems_base + problems
    else:
        raw = RawGraph(name=stem)
    raw.file = file
    name = data.get("name", stem)
    if not good_name(name):
        problems.append(
            Problem(
                f"a graph name is a word of at most 100 characters without '/' (it names the out directory), got {quote(name)}",
                file=file,
                field="name",
            )
        )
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
