"""A graph's wiring as a :class:`networkx.DiGraph`, and the walks the framework makes over it.

Edges run from the node that makes an output to the node that takes it.
Graphs, raw graphs (while files are loaded and edited) and the command
line's ``--target`` all ask the same questions of their wiring, and one
library answers them: a stable topological order, the cycle that forbids
one, the nodes a target needs and the nodes an edit reaches.
"""

from __future__ import annotations

from typing import Iterable

import networkx as nx

__all__ = ["ancestors", "descendants", "find_cycle", "stable_order", "wiring"]


def wiring(nodes: Iterable[str], edges: Iterable[tuple[str, str]]) -> nx.DiGraph:
    """The DiGraph of ``nodes`` (in their order) and ``edges`` (source, consumer); an edge's unknown end is
    added as a node, so a dangling reference never hides a cycle through it."""
    graph = nx.DiGraph()
    graph.add_nodes_from(nodes)
    graph.add_edges_from(edges)
    return graph


def stable_order(graph: nx.DiGraph) -> list[str]:
    """A topological order in which, of the nodes whose inputs are all made, the one first in the graph's
    node order comes next, so that the order is the same from run to run and follows the file where it can.
    Raises :class:`networkx.NetworkXUnfeasible` on a cycle."""
    position = {name: i for i, name in enumerate(graph.nodes)}
    return list(nx.lexicographical_topological_sort(graph, key=position.__getitem__))


def find_cycle(graph: nx.DiGraph) -> list[str] | None:
    """One cycle as the nodes along it in the data's direction, the first repeated at the end
    (``a -> b -> a``); None when the graph has none."""
    try:
        edges = nx.find_cycle(graph)
    except nx.NetworkXNoCycle:
        return None
    return [edges[0][0], *(consumer for _, consumer in edges)]


def ancestors(graph: nx.DiGraph, node: str) -> set[str]:
    """Every node whose outputs ``node`` needs, directly or through others (not ``node`` itself)."""
    return set(nx.ancestors(graph, node))


def descendants(graph: nx.DiGraph, node: str) -> set[str]:
    """Every node that takes ``node``'s outputs, directly or through others (not ``node`` itself)."""
    return set(nx.descendants(graph, node))
