"""Drawing a graph's DAG, coloured by what the cache says about each node: a PNG, or Mermaid or DOT text."""

from __future__ import annotations

from typing import Mapping

from ._plotting import png_bytes, pyplot
from .graph import Graph

__all__ = ["draw", "render_text"]

COLOURS = {"ran": "#4c9be8", "cached": "#6cc070", "would run": "#f0a030", "would run?": "#f5d08a"}


def draw(graph: Graph, status: Mapping[str, str]) -> bytes:
    """A PNG of ``graph`` with nodes coloured by ``status`` (see COLOURS)."""
    import networkx as nx

    plt = pyplot()
    from matplotlib.patches import Patch

    g = graph.digraph()
    layer: dict[str, int] = {}
    for node_id in graph.order():
        layer[node_id] = max((layer[r.node] + 1 for r in graph.nodes[node_id].inputs.values()), default=0)
    nx.set_node_attributes(g, layer, "layer")
    position = nx.multipartite_layout(g, subset_key="layer", align="vertical")
    width = max(layer.values(), default=0) + 1
    height = max(list(layer.values()).count(i) for i in set(layer.values())) if layer else 1
    fig, ax = plt.subplots(figsize=(max(6.0, 1.7 * width), max(4.0, 1.9 * height)))
    colours = [COLOURS.get(status.get(n, ""), "#dddddd") for n in g.nodes]
    nx.draw_networkx_edges(g, position, ax=ax, arrows=True, arrowsize=12, edge_color="#777777", node_size=2600)
    nx.draw_networkx_nodes(g, position, ax=ax, node_color=colours, node_size=2600, node_shape="s", edgecolors="#333333")
    labels = {n: f"{n}\n({graph.nodes[n].stage.name})" if graph.nodes[n].stage.name != n else n for n in g.nodes}
    nx.draw_networkx_labels(g, position, labels, ax=ax, font_size=7)
    ax.legend(handles=[Patch(color=c, label=s) for s, c in COLOURS.items()], loc="lower right", fontsize=7, frameon=False)
    ax.set_title(f"{graph.name}", fontsize=10)
    ax.axis("off")
    fig.tight_layout()
    return png_bytes(fig, dpi=120)


def _label(graph: Graph, node_id: str) -> str:
    stage = graph.nodes[node_id].stage.name
    return node_id if stage == node_id else f"{node_id} ({stage})"


def _dot(text: str) -> str:
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'


def render_text(graph: Graph, status: Mapping[str, str], format: str) -> str:
    """The DAG as Mermaid (``flowchart LR``) or Graphviz DOT text, nodes coloured by ``status``.

    DOT ids are quoted (``node`` and ``edge`` are keywords there); Mermaid
    ids get a prefix, since a node called ``end`` would end its flowchart.
    """
    order = graph.order()
    edges = [(ref.node, node_id, port) for node_id in order for port, ref in graph.nodes[node_id].inputs.items()]
    styles = {name: f"state{i}" for i, name in enumerate(COLOURS)}
    if format == "mermaid":
        lines = ["flowchart LR"]
        lines += [f'    n_{n}["{_label(graph, n)}"]' for n in order]
        lines += [f"    n_{a} -->|{port}| n_{b}" for a, b, port in edges]
        lines += [f"    classDef {styles[name]} fill:{colour},stroke:#333333" for name, colour in COLOURS.items()]
        for name in COLOURS:
            members = [n for n in order if status.get(n) == name]
            if members:
                lines.append(f"    class {','.join('n_' + n for n in members)} {styles[name]}")
        return "\n".join(lines) + "\n"
    if format == "dot":
        lines = [f"digraph {_dot(graph.name)} {{", "    rankdir=LR;", '    node [shape=box, style=filled, fillcolor="#dddddd"];']
        lines += [f'    {_dot(n)} [label={_dot(_label(graph, n))}, fillcolor="{COLOURS.get(status.get(n, ""), "#dddddd")}"];' for n in order]
        lines += [f"    {_dot(a)} -> {_dot(b)} [label={_dot(port)}];" for a, b, port in edges]
        return "\n".join([*lines, "}"]) + "\n"
    raise ValueError(f"unknown format {format!r}: mermaid or dot")
