"""Drawing a graph's DAG, coloured by what the cache says about each node: a PNG, or Mermaid or DOT text."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

from dagpipe._plotting import png_bytes, pyplot
from dagpipe.model.graph import Graph

__all__ = ["Layout", "draw", "layout", "render_text"]

COLOURS = {"ran": "#4c9be8", "cached": "#6cc070", "would run": "#f0a030", "would run?": "#f5d08a"}


@dataclass(frozen=True)
class Layout:
    """Where a layered drawing puts each node (box centre and size, px) and the path of each edge."""

    boxes: dict[str, tuple[float, float, float, float]]  # node -> (x, y, width, height)
    edges: list[tuple[str, str, list[tuple[float, float]]]]  # (source, consumer, points from box to box)
    size: tuple[int, int]


_CHAR_PX, _LINE_PX = 7.0, 15.0  # DejaVu Sans at 9 pt and 100 dpi, a little generous
_GAP_X, _GAP_Y, _MARGIN = 56.0, 22.0, 24.0


def layout(graph: Graph) -> Layout:
    """A layered (Sugiyama) drawing, left to right: each node in the column of its longest path from a
    source, an edge spanning several columns routed through a bend point in each, and the order
    within a column chosen by barycentres (sweeps right and left) so that few edges cross. Boxes fit
    their labels."""
    order = graph.order()
    column: dict[str, int] = {}
    for node_id in order:
        column[node_id] = max((column[r.node] + 1 for r in graph.nodes[node_id].inputs.values()), default=0)
    # an edge over several columns gets a bend point in each column between, so it can pass between boxes
    links: list[tuple[str, str]] = []
    chains: list[tuple[str, str, list[str]]] = []
    seen_edges: set[tuple[str, str]] = set()
    for node_id in order:
        for ref in graph.nodes[node_id].inputs.values():
            if (ref.node, node_id) in seen_edges:
                continue
            seen_edges.add((ref.node, node_id))
            hops = [ref.node] + [f"\0{ref.node}>{node_id}>{c}" for c in range(column[ref.node] + 1, column[node_id])] + [node_id]
            for c, bend in enumerate(hops[1:-1], start=column[ref.node] + 1):
                column[bend] = c
            links += list(zip(hops, hops[1:]))
            chains.append((ref.node, node_id, hops))
    columns: list[list[str]] = [[] for _ in range(max(column.values(), default=-1) + 1)]
    for name in [*order, *(n for n in column if n not in graph.nodes)]:
        columns[column[name]].append(name)
    before = {n: [a for a, b in links if b == n] for n in column}
    after = {n: [b for a, b in links if a == n] for n in column}
    rank = {n: float(i) for layer in columns for i, n in enumerate(layer)}
    for sweep in range(8):
        forward = sweep % 2 == 0
        for layer in columns[1:] if forward else columns[-2::-1]:
            for n in layer:
                neighbours = before[n] if forward else after[n]
                if neighbours:
                    rank[n] = sum(rank[m] for m in neighbours) / len(neighbours)
            layer.sort(key=lambda n: rank[n])
            for i, n in enumerate(layer):
                rank[n] = float(i)

    def box_size(name: str) -> tuple[float, float]:
        if name not in graph.nodes:
            return 0.0, 8.0
        lines = _label(graph, name).split("\n")
        return max(len(line) for line in lines) * _CHAR_PX + 18, len(lines) * _LINE_PX + 14

    sizes = {n: box_size(n) for n in column}
    widths = [max((sizes[n][0] for n in layer), default=0.0) for layer in columns]
    heights = [sum(sizes[n][1] for n in layer) + _GAP_Y * (len(layer) - 1) for layer in columns]
    height = max(heights, default=0.0) + 2 * _MARGIN + 30  # room for the title
    boxes, x = {}, _MARGIN
    for layer, width, used in zip(columns, widths, heights):
        y = 30 + _MARGIN + (height - 30 - 2 * _MARGIN - used) / 2
        for n in layer:
            w, h = sizes[n]
            boxes[n] = (x + width / 2, y + h / 2, w, h)
            y += h + _GAP_Y
        x += width + _GAP_X
    edges = []
    for source, consumer, hops in chains:
        sx, sy, sw, _ = boxes[source]
        cx, cy, cw, _ = boxes[consumer]
        points = [(sx + sw / 2, sy)] + [(boxes[h][0], boxes[h][1]) for h in hops[1:-1]] + [(cx - cw / 2, cy)]
        edges.append((source, consumer, points))
    real = {n: b for n, b in boxes.items() if n in graph.nodes}
    return Layout(real, edges, (int(round(x - _GAP_X + _MARGIN)), int(round(height))))


def draw(graph: Graph, status: Mapping[str, str]) -> bytes:
    """A PNG of ``graph`` laid out in layers (:func:`layout`), nodes coloured by ``status`` (see COLOURS)."""
    plt = pyplot()
    from matplotlib.patches import FancyArrowPatch, FancyBboxPatch, Patch  # lazy, for start-up: matplotlib
    from matplotlib.path import Path as CurvePath

    placed = layout(graph)
    width, height = max(placed.size[0], 420), placed.size[1] + 40
    fig = plt.figure(figsize=(width / 100, height / 100), dpi=100)
    ax = fig.add_axes((0, 0, 1, 1))
    ax.set_xlim(0, width)
    ax.set_ylim(height, 0)
    ax.axis("off")
    for _, _, points in placed.edges:
        # a smooth curve through the bend points: horizontal tangents at every point
        vertices, codes = [points[0]], [CurvePath.MOVETO]
        for (x0, y0), (x1, y1) in zip(points, points[1:]):
            middle = (x0 + x1) / 2
            vertices += [(middle, y0), (middle, y1), (x1, y1)]
            codes += [CurvePath.CURVE4] * 3
        ax.add_patch(
            FancyArrowPatch(
                path=CurvePath(vertices, codes), arrowstyle="-|>", mutation_scale=10, color="#777777", linewidth=1, shrinkA=0, shrinkB=0
            )
        )
    for node_id, (x, y, w, h) in placed.boxes.items():
        colour = COLOURS.get(status.get(node_id, ""), "#dddddd")
        ax.add_patch(
            FancyBboxPatch(
                (x - w / 2, y - h / 2), w, h, boxstyle="round,pad=0,rounding_size=5", facecolor=colour, edgecolor="#333333", linewidth=1
            )
        )
        ax.text(x, y, _label(graph, node_id), ha="center", va="center", fontsize=9, linespacing=1.15)
    ax.text(_MARGIN, 22, graph.name, fontsize=11, fontweight="bold", va="center")
    ax.legend(handles=[Patch(color=c, label=s) for s, c in COLOURS.items()], loc="lower right", fontsize=8, frameon=False, ncol=4)
    return png_bytes(fig)


def _label(graph: Graph, node_id: str, separator: str = "\n") -> str:
    stage = graph.nodes[node_id].stage.name
    return node_id if stage == node_id else f"{node_id}{separator}({stage})"


def _dot(text: str) -> str:
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'


def render_text(graph: Graph, status: Mapping[str, str], format: str) -> str:
    """The DAG as Mermaid (``flowchart LR``) or Graphviz DOT text, nodes coloured by ``status``.

    DOT ids are quoted (``node`` and ``edge`` are keywords there); Mermaid
    ids get a prefix, since a node called ``end`` would end its flowchart.
    A port fed by the previous frame (``previous:``) is a dashed edge.
    """
    order = graph.order()
    edges = [(ref.node, node_id, port) for node_id in order for port, ref in graph.nodes[node_id].inputs.items()]
    # a port fed by the frame before: a dashed edge, labelled so
    carried = [(ref.node, node_id, f"{port} (previous frame)") for node_id in order for port, ref in graph.nodes[node_id].previous.items()]
    styles = {name: f"state{i}" for i, name in enumerate(COLOURS)}
    if format == "mermaid":
        lines = ["flowchart LR"]
        lines += [f'    n_{n}["{_label(graph, n, " ")}"]' for n in order]
        lines += [f"    n_{a} -->|{port}| n_{b}" for a, b, port in edges]
        lines += [f"    n_{a} -.->|{port}| n_{b}" for a, b, port in carried]
        lines += [f"    classDef {styles[name]} fill:{colour},stroke:#333333" for name, colour in COLOURS.items()]
        for name in COLOURS:
            members = [n for n in order if status.get(n) == name]
            if members:
                lines.append(f"    class {','.join('n_' + n for n in members)} {styles[name]}")
        return "\n".join(lines) + "\n"
    if format == "dot":
        lines = [f"digraph {_dot(graph.name)} {{", "    rankdir=LR;", '    node [shape=box, style=filled, fillcolor="#dddddd"];']
        lines += [
            f'    {_dot(n)} [label={_dot(_label(graph, n, " "))}, fillcolor="{COLOURS.get(status.get(n, ""), "#dddddd")}"];' for n in order
        ]
        lines += [f"    {_dot(a)} -> {_dot(b)} [label={_dot(port)}];" for a, b, port in edges]
        lines += [f"    {_dot(a)} -> {_dot(b)} [label={_dot(port)}, style=dashed];" for a, b, port in carried]
        return "\n".join([*lines, "}"]) + "\n"
    raise ValueError(f"unknown format {format!r}: mermaid or dot")
