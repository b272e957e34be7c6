"""dagpipe show: a layered drawing of the DAG that fits its labels, and its Mermaid/DOT text."""

from __future__ import annotations

import itertools

import dagpipe
from dagpipe.presentation.show import _CHAR_PX, _label, layout
from tests.conftest import ROOT


def test_v6_layout_is_layered_and_fits_its_labels():
    graph = dagpipe.load_graph(ROOT / "graphs" / "v6.yaml")
    placed = layout(graph)
    width, height = placed.size
    boxes = placed.boxes
    assert set(boxes) == set(graph.nodes)
    for node_id, (x, y, w, h) in boxes.items():
        # inside the picture, and wide enough for its longest label line at the drawing's font
        assert w / 2 <= x <= width - w / 2 and h / 2 <= y <= height - h / 2
        assert w >= max(len(line) for line in _label(graph, node_id).split("\n")) * _CHAR_PX
        # every input lies in a column to the left: edges run left to right
        for ref in graph.nodes[node_id].inputs.values():
            assert boxes[ref.node][0] < x
    for (a, (xa, ya, wa, ha)), (b, (xb, yb, wb, hb)) in itertools.combinations(boxes.items(), 2):
        assert abs(xa - xb) >= (wa + wb) / 2 or abs(ya - yb) >= (ha + hb) / 2, f"{a} and {b} overlap"
    # each edge starts on its source's right side and ends on its consumer's left side
    for source, consumer, points in placed.edges:
        assert points[0][0] == boxes[source][0] + boxes[source][2] / 2
        assert points[-1][0] == boxes[consumer][0] - boxes[consumer][2] / 2
        assert all(p[0] < q[0] for p, q in zip(points, points[1:]))
