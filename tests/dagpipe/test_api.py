"""The Python API for notebooks: graphs from data or text, edited without files, readable reprs."""

from __future__ import annotations

import numpy as np
import pytest

import dagpipe
from dagpipe.errors import GraphError
from tests.conftest import write
from tests.dagpipe.model.test_graph_files import CHAIN

DATA = {
    "name": "notebook",
    "nodes": {
        "make": {"stage": "toy_make", "config": {"n": 16}},
        "scale": {"stage": "toy_scale", "inputs": {"numbers": "make"}, "config": {"factor": 3}},
        "summary": {"stage": "toy_summary", "inputs": {"numbers": "scale"}},
    },
}


class TestLoadGraph:
    def test_from_data_text_and_file_alike(self, tmp_path, cache_dir):
        path = write(tmp_path / "chain.yaml", CHAIN)
        from_file = dagpipe.load_graph(path)
        from_text = dagpipe.load_graph(CHAIN)
        from_data = dagpipe.load_graph({"name": "chain", "nodes": {k: dict(v) for k, v in _chain_nodes().items()}})
        assert from_text.file == "<graph text>" and from_data.file == "<graph data>"
        keys = [dagpipe.run(g, cache=cache_dir).keys for g in (from_file, from_text, from_data)]
        assert keys[0] == keys[1] == keys[2]  # the same graph, whatever it was read from

    def test_relative_paths_from_base_dir(self, tmp_path):
        write(tmp_path / "sub" / "chain.yaml", CHAIN)
        graph = dagpipe.load_graph("extends: chain.yaml\nnodes:\n  scale: {config: {factor: 5}}\n", base_dir=tmp_path / "sub")
        assert graph.nodes["scale"].config.factor == 5 and list(graph.nodes) == ["make", "scale", "clip", "summary"]

    def test_problems_name_the_source(self):
        with pytest.raises(GraphError) as caught:
            dagpipe.load_graph({"nodes": {"make": {"stage": "toy_makee"}}})
        assert "<graph data>: node 'make': field 'stage': unknown stage 'toy_makee' (did you mean 'toy_make'?)" in str(caught.value)
        with pytest.raises(GraphError, match="<graph text>: invalid YAML"):
            dagpipe.load_graph("nodes: [unclosed\n")
        with pytest.raises(GraphError, match="a graph is a file path, a mapping or YAML text"):
            dagpipe.load_graph(42)


def _chain_nodes() -> dict:
    import yaml

    return yaml.safe_load(CHAIN)["nodes"]


class TestEditing:
    def test_with_set_drop_insert(self, cache_dir):
        graph = dagpipe.load_graph(DATA)
        wider = graph.with_set({"scale.factor": 4, "make.n": 8})
        assert wider.nodes["scale"].config.factor == 4 and graph.nodes["scale"].config.factor == 3  # a new graph
        clipped = wider.insert("clip", "toy_clip", after="scale", config={"limit": 1.0})
        assert str(clipped.nodes["clip"].inputs["numbers"]) == "scale.numbers"
        assert str(clipped.nodes["summary"].inputs["numbers"]) == "clip.numbers"
        back = clipped.drop("clip")
        assert "clip" not in back.nodes and str(back.nodes["summary"].inputs["numbers"]) == "scale.numbers"
        runs = [dagpipe.run(g, cache=cache_dir) for g in (wider, clipped, back)]
        assert runs[2].status == {"make": "cached", "scale": "cached", "summary": "cached"}
        values = np.asarray(runs[1].output("clip").values)
        assert values.max() <= 1.0

    def test_edits_are_validated(self):
        graph = dagpipe.load_graph(DATA)
        with pytest.raises(GraphError, match="with_set: node 'scale': field 'factr'"):
            graph.with_set({"scale.factr": 2})
        with pytest.raises(GraphError, match="cannot drop unknown node"):
            graph.drop("nosuch")
        with pytest.raises(GraphError, match="'after' names an unknown node"):
            graph.insert("clip", "toy_clip", after="nosuch")
        with pytest.raises(GraphError, match="already has a node"):
            graph.insert("scale", "toy_clip", after="make")

    def test_insert_wires_other_inputs_and_wrong_types_are_clear(self):
        graph = dagpipe.load_graph(DATA)
        added = graph.insert("both", "toy_add", after="scale", inputs={"b": "make"})
        assert {p: str(r) for p, r in added.nodes["both"].inputs.items()} == {"b": "make.numbers", "a": "scale.numbers"}
        for call, message in [
            (lambda: graph.drop(["scale"]), "expected node ids, each a string, got list"),
            (lambda: graph.with_set("scale.factor=2"), "expected a mapping"),
            (lambda: graph.with_set({1: 2}), "'node.field' strings"),
            (lambda: graph.insert("x", "toy_clip", after="scale", config=5), "config as a mapping"),
        ]:
            with pytest.raises(GraphError, match=message):
                call()

    def test_one_line_yaml_text(self):
        assert dagpipe.load_graph("{name: one, nodes: {make: {stage: toy_make}}}").name == "one"
        with pytest.raises(GraphError, match="<graph text>: field 'extends': 'extends' file not found"):
            dagpipe.load_graph("extends: no_such_base.yaml")

    def test_without_then_edit_keeps_the_nodes_out(self):
        graph = dagpipe.load_graph(DATA).without(["summary"]).with_set({"scale.factor": 2})
        assert list(graph.nodes) == ["make", "scale"]


def test_reprs(cache_dir):
    graph = dagpipe.load_graph(DATA)
    text = repr(graph)
    assert text.splitlines()[0] == "<Graph 'notebook' from <graph data>: 3 nodes, outputs summary>"
    assert "scale    toy_scale(numbers=make.numbers)" in text
    html = graph._repr_html_()
    assert "<table>" in html and "<b>scale</b>" in html and "factor=3" in html
    result = dagpipe.run(graph, cache=cache_dir)
    text = repr(result)
    assert text.startswith("<RunResult 'notebook': 3 ran, 0 cached") and "  summary  ran" in text
    assert "<td>toy_summary</td><td>ran</td>" in result._repr_html_()


def test_the_lazy_exports_are_declared_for_type_checkers():
    import ast

    import dagpipe

    tree = ast.parse(open(dagpipe.__file__).read())
    block = next(n for n in tree.body if isinstance(n, ast.If) and getattr(n.test, "id", "") == "TYPE_CHECKING")
    declared = {(i.module, a.name) for i in block.body if isinstance(i, ast.ImportFrom) for a in i.names}
    assert declared == {(module, name) for name, module in dagpipe._EXPORTS.items()}
    assert sorted(dagpipe.__all__) == sorted([*dagpipe._EXPORTS, "__version__"])
    for name in dagpipe._EXPORTS:
        assert getattr(dagpipe, name) is not None


@pytest.mark.parametrize(
    "old, new",
    [
        ("dagpipe.graph", "dagpipe.model.graph"),
        ("dagpipe.testing", "dagpipe.cache.testing"),
        ("dagpipe.runner", "dagpipe.execution.runner"),
        ("dagpipe.store", "dagpipe.cache.store"),
    ],
)
def test_the_old_module_paths_still_import_with_a_warning(old, new):
    import importlib
    import sys

    sys.modules.pop(old, None)
    with pytest.warns(DeprecationWarning, match=f"{old} is now {new}"):
        module = importlib.import_module(old)
    assert module is importlib.import_module(new)
