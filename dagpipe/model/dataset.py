"""Datasets: one graph run once per frame.

A stage's config class may define ``dataset_frames(self)``, returning None (the
config is one frame) or a list of ``(name, updates)``: one frame per item,
in which the node's config is the original updated with ``updates`` (and
validated again). A graph with such a node expands into one graph per frame;
in every node's file fields ``{frame}`` stands for the frame's name
(``masks/{frame}.json``), and a file field marked per frame
(``FileRef(per_frame=True)``) must name a different file in each frame.
Everything downstream gets its own cache keys per frame, and frames that
share a computation share its cache entry.
dagpipe knows nothing of what a frame is: the stage package decides (a
folder of image pairs, a list file, seeds of a synthetic scene).

A config that can read its frames from a folder as they appear (a live
run, ``dagpipe run GRAPH --follow DIR``) also defines
``dataset_follow(self, directory)``, returning the config updates that
make it list ``directory``'s frames (:func:`follow_dataset`).
"""

from __future__ import annotations

import dataclasses
import math
import statistics
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, Container, Mapping, Sequence

from pydantic import ValidationError

from dagpipe.errors import GraphError, InputError, Problem
from dagpipe.fileio import safe_component
from dagpipe.model.graph import Graph, Node
from dagpipe.model.primitives import file_fields
from dagpipe.model.units import resolve_units

FRAME = "{frame}"

__all__ = ["Frame", "expand_frames", "follow_dataset", "aggregate_metrics"]


@dataclass(frozen=True)
class Frame:
    name: str
    graph: Graph


def expand_frames(graph: Graph, *, allow_empty: bool = False, listed_only: Container[str] = ()) -> list[Frame] | None:
    """The graph's frames, or None when no node expands (a single-frame graph).

    A dataset without frames is an error, unless ``allow_empty`` (a folder
    followed as it fills: ``[]``). A frame named in ``listed_only`` is
    listed by its name only, its graph the dataset's own, not built (a live
    run's frames already done: building hundreds of frames' graphs on every
    look of the folder would cost a core).
    """
    expanding = []
    for node in graph.nodes.values():
        frames_of = getattr(node.config, "dataset_frames", None)
        if not callable(frames_of):
            continue
        try:
            frames = frames_of()
        except InputError as exc:
            raise node.locate(exc, graph.file) from None
        if frames is not None:
            expanding.append((node, list(frames)))
    if not expanding:
        return None
    if len(expanding) > 1:
        owners = ", ".join(f"'{n.id}'" for n, _ in expanding)
        raise GraphError(Problem(f"only one node may define the frames of a dataset, but {owners} do", file=graph.file))
    node, frames = expanding[0]
    where = node.file or graph.file
    if not frames:
        if allow_empty:
            return []
        raise InputError("the dataset has no frames", node=node.id, graph=where)
    # frames are directories of the out dir: names that differ only in characters a path cannot hold collide
    names = [safe_component(str(name)) for name, _ in frames]
    duplicate = next((n for n in names if names.count(n) > 1), None)
    if duplicate is not None:
        raise InputError(f"two frames are called '{duplicate}' (as directory names)", node=node.id, graph=where)
    result = []
    for name, updates in frames:
        if str(name) in listed_only:
            result.append(Frame(str(name), graph))
            continue
        nodes = {
            other.id: _frame_node(other, str(name), updates if other.id == node.id else {}, graph.file) for other in graph.nodes.values()
        }
        # each frame's source knows its own size: its units convert anew
        nodes = resolve_units(nodes, graph.file)
        result.append(Frame(str(name), dataclasses.replace(graph, name=f"{graph.name}.{name}", nodes=MappingProxyType(nodes))))
    built = [f for f in result if f.name not in listed_only]
    if len(built) > 1:
        _check_per_frame_files(built, graph.file)
    return result


def follow_dataset(graph: Graph, directory: str) -> Graph:
    """``graph`` with its dataset node reading the frames of ``directory`` (see the module's notes).

    Raises :class:`GraphError` when no node of the graph can follow a folder.
    """
    for node in graph.nodes.values():
        follow = getattr(node.config, "dataset_follow", None)
        if not callable(follow):
            continue
        values = {**_declared(node).model_dump(), **follow(directory)}
        try:
            config = type(node.config).model_validate(values)
        except ValidationError as exc:
            first = exc.errors()[0]
            raise InputError(
                f"--follow: {first['msg']}",
                field=".".join(str(p) for p in first["loc"]) or None,
                node=node.id,
                graph=node.file or graph.file,
            ) from None
        nodes = {**graph.nodes, node.id: dataclasses.replace(node, config=config, declared=None)}
        return dataclasses.replace(graph, nodes=MappingProxyType(resolve_units(nodes, graph.file)))
    sources = ", ".join(f"'{n.id}' ({n.stage.name})" for n in graph.nodes.values() if not n.inputs) or "none"
    raise GraphError(
        Problem(
            f"--follow needs a node that reads its frames from a folder, and no node of this graph can (its sources: {sources}); "
            "give the source node a stage whose config follows a folder (one that defines dataset_follow)",
            file=graph.file,
        )
    )


def _declared(node: Node) -> Any:
    """The node's config as written (before unit conversion, :mod:`dagpipe.model.units`)."""
    return node.declared if node.declared is not None else node.config


def _frame_node(node: Node, name: str, updates: dict[str, Any], graph_file: str | None) -> Node:
    """``node`` in frame ``name``: its declared config updated and ``{frame}`` in its file fields replaced
    (units are converted for the frame afterwards)."""
    declared = _declared(node)
    values = {**declared.model_dump(), **updates}
    for field in file_fields(type(declared)):
        if isinstance(values.get(field), str) and FRAME in values[field]:
            values[field] = values[field].replace(FRAME, name)
    if not updates and values == declared.model_dump():
        return node
    try:
        config = type(declared).model_validate(values)
    except ValidationError as exc:
        first = exc.errors()[0]
        where: str | None = ".".join(str(p) for p in first["loc"]) or None
        raise InputError(f"frame '{name}': {first['msg']}", field=where, node=node.id, graph=node.file or graph_file) from None
    return dataclasses.replace(node, config=config, declared=None)


def _check_per_frame_files(frames: list[Frame], graph_file: str | None) -> None:
    """Refuse a per-frame file that every frame would read: masks of one image used for all."""
    first = frames[0].graph
    for node_id, node in first.nodes.items():
        for field in file_fields(type(node.config), per_frame=True):
            values = {getattr(f.graph.nodes[node_id].config, field) for f in frames}
            if len(values) == 1 and None not in values:
                raise InputError(
                    f"every frame of the dataset would read this same file, which belongs to one frame: give a path "
                    f"with {FRAME} for the frame's name (e.g. masks/{FRAME}.json)",
                    field=field,
                    file=str(next(iter(values))),
                    node=node_id,
                    graph=node.file or graph_file,
                )


def aggregate_metrics(per_frame: Sequence[Mapping[str, Any] | None]) -> dict[str, dict[str, float]]:
    """Mean, median, min, max and count over frames of every finite numeric scalar metric."""
    values: dict[str, list[float]] = {}
    for metrics in per_frame:
        for key, value in (metrics or {}).items():
            if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
                values.setdefault(key, []).append(float(value))
    summary = {}
    for key, items in values.items():
        summary[key] = {
            "mean": statistics.fmean(items),
            "median": statistics.median(items),
            "min": min(items),
            "max": max(items),
            "frames": len(items),
        }
    return summary
