"""Datasets: one graph run once per frame.

A stage's config class may define ``dataset_frames(self)``, returning None (the
config is one frame) or a list of ``(name, updates)``: one frame per item,
in which the node's config is the original updated with ``updates`` (and
validated again). A graph with such a node expands into one graph per frame,
identical except for that node; everything downstream gets its own cache
keys per frame, and frames that share a computation share its cache entry.
dagpipe knows nothing of what a frame is: the stage package decides (a
folder of image pairs, a list file, seeds of a synthetic scene).
"""

from __future__ import annotations

import dataclasses
import math
import statistics
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, Mapping, Sequence

from pydantic import ValidationError

from .errors import GraphError, InputError, Problem
from .graph import Graph
from .store import safe_component

__all__ = ["Frame", "expand_frames", "aggregate_metrics"]


@dataclass(frozen=True)
class Frame:
    name: str
    graph: Graph


def expand_frames(graph: Graph) -> list[Frame] | None:
    """The graph's frames, or None when no node expands (a single-frame graph)."""
    expanding = []
    for node in graph.nodes.values():
        frames_of = getattr(node.config, "dataset_frames", None)
        if not callable(frames_of):
            continue
        try:
            frames = frames_of()
        except InputError as exc:
            raise exc.located(node=node.id, graph=node.file or graph.file) from None
        if frames is not None:
            expanding.append((node, list(frames)))
    if not expanding:
        return None
    if len(expanding) > 1:
        names = ", ".join(f"'{n.id}'" for n, _ in expanding)
        raise GraphError(Problem(f"only one node may define the frames of a dataset, but {names} do", file=graph.file))
    node, frames = expanding[0]
    where = node.file or graph.file
    if not frames:
        raise InputError("the dataset has no frames", node=node.id, graph=where)
    # frames are directories of the out dir: names that differ only in characters a path cannot hold collide
    names = [safe_component(str(name)) for name, _ in frames]
    duplicate = next((n for n in names if names.count(n) > 1), None)
    if duplicate is not None:
        raise InputError(f"two frames are called '{duplicate}' (as directory names)", node=node.id, graph=where)
    result = []
    base = node.config.model_dump()
    for name, updates in frames:
        try:
            config = type(node.config).model_validate({**base, **updates})
        except ValidationError as exc:
            first = exc.errors()[0]
            field = ".".join(str(p) for p in first["loc"]) or None
            raise InputError(f"frame '{name}': {first['msg']}", field=field, node=node.id, graph=where) from None
        nodes = dict(graph.nodes)
        nodes[node.id] = dataclasses.replace(node, config=config)
        result.append(Frame(str(name), dataclasses.replace(graph, name=f"{graph.name}.{name}", nodes=MappingProxyType(nodes))))
    return result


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
