from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from dagpipe import load_graph, stage
from dagpipe.cli import main
from dagpipe.errors import GraphError
from tests.conftest import write
from tests.toy_stages import toy_add

CHAIN = """
name: chain
nodes:
  make: {stage: toy_make, config: {n: 16}}
  scale: {stage: toy_scale, inputs: {numbers: make}, config: {factor: 3}}
  clip: {stage: toy_clip, inputs: {numbers: scale}}
  summary: {stage: toy_summary, inputs: {numbers: clip}}
"""


@pytest.fixture
def chain(tmp_path: Path) -> Path:
    return write(tmp_path / "chain.yaml", CHAIN)


def problems(path: Path, overrides=None) -> list[str]:
    with pytest.raises(GraphError) as info:
        load_graph(path, overrides)
    return [str(p) for p in info.value.problems]


class TestValidation:
    def test_a_long_location_keeps_its_end(self):
        from dagpipe.errors import Problem

        where = "/deep" * 60 + "/spec.yaml: variant 'limit=-1'"
        text = str(Problem("bad", file=where, node="clip"))
        assert text.endswith("/spec.yaml: variant 'limit=-1': node 'clip': bad") and f"({len(where)} characters)" in text
        assert len(text) < 200

    def test_every_error_kind_reported_together(self, tmp_path):
        path = write(
            tmp_path / "bad.yaml",
            """
nodes:
  make: {stage: toy_mak}
  scale: {stage: toy_scale, inputs: {numberz: make}, config: {factr: 2}}
  clip: {stage: toy_clip, inputs: {numbers: summary}, config: {limit: -1}}
  summary: {stage: toy_summary, inputs: {numbers: clip}}
  add: {stage: toy_add, inputs: {a: summary}}
  lonely: {stage: toy_scale}
""",
        )
        found = "\n".join(problems(path))
        assert "node 'make': field 'stage': unknown stage 'toy_mak' (did you mean 'toy_make'?)" in found
        assert "node 'scale': field 'inputs.numberz': unknown input port" in found and "did you mean 'numbers'" in found
        assert "node 'scale': field 'factr': unknown field for stage 'toy_scale' (did you mean 'factor'?)" in found
        assert "node 'clip': field 'limit': invalid value -1" in found
        assert "type mismatch: 'summary.summary' gives Summary" in found
        assert "cycle: " in found and "clip" in found and "summary" in found
        assert "node 'lonely': field 'inputs.numbers': missing input" in found
        assert all(line.startswith(str(path.name)) or str(path) in line or "bad.yaml" in line for line in found.splitlines())

    def test_unknown_output_and_node(self, tmp_path):
        path = write(
            tmp_path / "g.yaml",
            "nodes:\n  make: {stage: toy_make}\n  s: {stage: toy_scale, inputs: {numbers: make.nope}}\n  t: {stage: toy_scale, inputs: {numbers: mkae}}\n",
        )
        found = "\n".join(problems(path))
        assert "unknown port: node 'make' has no output 'nope'" in found
        assert "missing input: no node 'mkae' (did you mean 'make'?)" in found

    def test_invalid_yaml_and_python_tags(self, tmp_path):
        assert "invalid YAML at line 3" in problems(write(tmp_path / "a.yaml", "nodes:\n  a: [unclosed\n"))[0]
        tagged = write(tmp_path / "b.yaml", "nodes: !!python/object/apply:os.system ['echo pwned']\n")
        assert "YAML tags that construct objects are not allowed" in problems(tagged)[0]

    def test_unknown_top_level_key(self, tmp_path):
        found = problems(write(tmp_path / "c.yaml", "nodez: {}\n"))
        assert "unknown key 'nodez' (did you mean 'nodes'?)" in found[0]

    def test_missing_extends(self, tmp_path):
        found = problems(write(tmp_path / "d.yaml", "extends: nowhere.yaml\n"))
        assert "'extends' file not found: nowhere.yaml" in found[0]

    def test_extends_cycle(self, tmp_path):
        write(tmp_path / "a.yaml", "extends: b.yaml\n")
        write(tmp_path / "b.yaml", "extends: a.yaml\n")
        assert "'extends' forms a cycle" in problems(tmp_path / "a.yaml")[0]

    def test_override_unknown_node_and_bad_value(self, chain):
        found = "\n".join(problems(chain, {"scael.factor": 2, "clip.limit": "big"}))
        assert "--set: node 'scael'" in found and "did you mean 'scale'" in found
        assert "--set: node 'clip': field 'limit': invalid value 'big'" in found

    def test_validate_command_exit_status(self, chain, tmp_path, capsys):
        assert main(["validate", str(chain)]) == 0
        bad = write(tmp_path / "bad.yaml", "nodes:\n  x: {stage: nope}\n")
        assert main(["validate", str(bad)]) == 2
        err = capsys.readouterr().err
        assert "unknown stage 'nope'" in err and "Traceback" not in err


class TestComposition:
    def test_extends_override_replace_insert_drop(self, chain, tmp_path):
        variant = write(
            tmp_path / "variant.yaml",
            """
extends: chain.yaml
name: variant
nodes:
  scale: {config: {factor: 5}}
  clip: {stage: toy_scale, config: {factor: 0.5}}
  extra: {stage: toy_scale, after: make, config: {factor: 10}}
drop: [clip]
""",
        )
        graph = load_graph(variant)
        assert graph.name == "variant"
        assert list(graph.nodes) == ["make", "scale", "summary", "extra"]
        assert graph.nodes["scale"].config.factor == 5
        assert str(graph.nodes["scale"].inputs["numbers"]) == "extra.numbers"
        assert str(graph.nodes["extra"].inputs["numbers"]) == "make.numbers"
        assert str(graph.nodes["summary"].inputs["numbers"]) == "scale.numbers"

    def test_insert_leaves_a_pinned_input_wired_to_its_producer(self, tmp_path):
        write(
            tmp_path / "g.yaml",
            "nodes:\n  make: {stage: toy_make}\n  scale: {stage: toy_scale, inputs: {numbers: make}}\n"
            "  compare: {stage: toy_compare, inputs: {numbers: make, baseline: make}}\n",
        )
        graph = load_graph(write(tmp_path / "v.yaml", "extends: g.yaml\nnodes:\n  clip: {stage: toy_clip, after: make}\n"))
        assert {port: str(ref) for port, ref in graph.nodes["compare"].inputs.items()} == {
            "numbers": "clip.numbers",
            "baseline": "make.numbers",
        }
        assert str(graph.nodes["scale"].inputs["numbers"]) == "clip.numbers"
        with pytest.raises(TypeError, match="pinned names no input of it"):
            stage("toy_bad_reference", pinned=("nosuch",))(toy_add)
        # after a node whose only consumer pins it: the insert would change nothing, and says so
        write(
            tmp_path / "p.yaml",
            "nodes:\n  make: {stage: toy_make}\n  compare: {stage: toy_compare, inputs: {numbers: make, baseline: make}}\n",
        )
        write(
            tmp_path / "q.yaml", "extends: p.yaml\nnodes:\n  compare: {inputs: {numbers: make}}\n  clip: {stage: toy_clip, after: make}\n"
        )
        with pytest.raises(GraphError, match="no consumer of 'make' takes this node's output"):
            load_graph(tmp_path / "q.yaml")

    def test_insert_keeps_inputs_the_same_file_writes(self, tmp_path):
        base = write(
            tmp_path / "base.yaml",
            "nodes:\n  make: {stage: toy_make}\n  summary: {stage: toy_summary, inputs: {numbers: make}}\n"
            "  add: {stage: toy_add, inputs: {a: make, b: make}}\n",
        )
        variant = write(
            tmp_path / "v.yaml",
            f"extends: {base.name}\nnodes:\n  scale: {{stage: toy_scale, after: make}}\n  add: {{inputs: {{b: make}}}}\n",
        )
        graph = load_graph(variant)
        assert str(graph.nodes["summary"].inputs["numbers"]) == "scale.numbers"
        assert str(graph.nodes["add"].inputs["a"]) == "scale.numbers"
        assert str(graph.nodes["add"].inputs["b"]) == "make.numbers"  # written here: kept

    def test_replacing_a_stage_starts_its_config_afresh(self, chain, tmp_path):
        variant = write(tmp_path / "v.yaml", "extends: chain.yaml\nnodes:\n  scale: {stage: toy_clip}\n")
        graph = load_graph(variant)
        assert graph.nodes["scale"].stage.name == "toy_clip"
        assert graph.nodes["scale"].config.limit == 100.0

    def test_dropping_an_output_keeps_its_input_as_the_output(self, tmp_path):
        write(
            tmp_path / "g.yaml",
            "nodes:\n  make: {stage: toy_make}\n  clip: {stage: toy_clip, inputs: {numbers: make}}\n"
            "  summary: {stage: toy_summary, inputs: {numbers: clip}}\noutputs: [clip, summary]\n",
        )
        dropped = write(tmp_path / "d.yaml", "extends: g.yaml\ndrop: [clip]\n")
        assert load_graph(dropped).outputs == ("make", "summary")

    def test_drop_rewires_through_the_filtered_input_not_a_side_input(self, tmp_path):
        # toy_add's 'b' is optional: written first, it must still not be taken for the data 'a'
        write(
            tmp_path / "g.yaml",
            "nodes:\n  make: {stage: toy_make}\n  side: {stage: toy_scale, inputs: {numbers: make}}\n"
            "  main: {stage: toy_clip, inputs: {numbers: make}}\n  add: {stage: toy_add, inputs: {b: side, a: main}}\n"
            "  summary: {stage: toy_summary, inputs: {numbers: add}}\noutputs: [add, summary]\n",
        )
        graph = load_graph(write(tmp_path / "d.yaml", "extends: g.yaml\ndrop: [add]\n"))
        assert str(graph.nodes["summary"].inputs["numbers"]).startswith("main") and graph.outputs == ("main", "summary")
        inserted = load_graph(write(tmp_path / "i.yaml", "extends: g.yaml\nnodes:\n  late: {stage: toy_add, after: main}\n"))
        assert str(inserted.nodes["late"].inputs["a"]).startswith("main") and "b" not in inserted.nodes["late"].inputs

    def test_drop_that_cannot_rewire(self, tmp_path):
        path = write(
            tmp_path / "g.yaml",
            "nodes:\n  make: {stage: toy_make}\n  summary: {stage: toy_summary, inputs: {numbers: make}}\n"
            "  scale: {stage: toy_scale, inputs: {numbers: make}}\ndrop: [make]\n",
        )
        assert any("cannot drop" in p for p in problems(path))

    def test_graph_is_frozen(self, chain):
        graph = load_graph(chain)
        with pytest.raises(TypeError):
            graph.nodes["x"] = None  # type: ignore[index]
        from pydantic import ValidationError

        with pytest.raises(ValidationError, match="frozen"):
            graph.nodes["scale"].config.factor = 9


class TestStageOverrides:
    """--stage NODE=STAGE (and --set NODE.stage=STAGE) give a node another stage, validated like any override."""

    def test_stage_override_starts_config_afresh_and_sets_apply_to_the_new_stage(self, chain):
        # the field belongs to the new stage whatever the order of the overrides
        graph = load_graph(chain, {"make.stop": 5.0, "make.stage": "toy_range"})
        assert graph.nodes["make"].stage.name == "toy_range" and graph.nodes["make"].config.stop == 5.0
        assert graph.nodes["scale"].inputs["numbers"].node == "make"

    def test_cli_stage_and_set_stage_are_the_same(self, chain, capsys):
        from dagpipe.model.edits import parse_overrides

        assert parse_overrides([], ["make=toy_range"]) == parse_overrides(["make.stage=toy_range"]) == {"make.stage": "toy_range"}
        assert main(["validate", str(chain), "--stage", "make=toy_range", "--set", "make.stop=3"]) == 0
        assert main(["validate", str(chain), "--stage", "make"]) == 2
        assert "expected NODE=STAGE" in capsys.readouterr().err

    def test_unknown_stage_and_node(self, chain):
        found = problems(chain, {"make.stage": "toy_rang", "nope.stage": "toy_range"})
        assert any("node 'make': field 'stage': unknown stage 'toy_rang' (did you mean 'toy_range'?)" in p for p in found)
        assert any("node 'nope'" in p and "unknown node" in p for p in found)

    def test_a_field_of_another_source_names_the_stage_to_use(self, chain):
        (found,) = problems(chain, {"make.stop": 5.0})
        assert "unknown field for stage 'toy_make'" in found and "it is a field of stage 'toy_range'" in found
        assert "--stage make=toy_range" in found and "'stage: toy_range' in a graph file" in found

    def test_an_unconnected_input_is_wired_to_the_one_output_of_its_type(self, tmp_path):
        path = write(tmp_path / "g.yaml", "nodes:\n  make: {stage: toy_make}\n  summary: {stage: toy_summary, inputs: {numbers: make}}\n")
        graph = load_graph(path, {"summary.stage": "toy_add"})
        assert str(graph.nodes["summary"].inputs["a"]) == "make.numbers" and "b" not in graph.nodes["summary"].inputs

    def test_several_candidates_are_named_not_guessed(self, chain):
        (found,) = problems(chain, {"summary.stage": "toy_add"})
        assert "missing input: port 'a'" in found and "connect one of make, scale, clip" in found

    def test_type_mismatch_suggests_only_stages_that_fit(self, tmp_path):
        # no stage gives a Summary from Figures: nothing is suggested (the stereo sources' case is in tests/stages)
        path = write(
            tmp_path / "g.yaml",
            "nodes:\n  make: {stage: toy_make}\n  plot: {stage: toy_plot, inputs: {numbers: make}}\n"
            "  summary: {stage: toy_summary, inputs: {numbers: plot}}\n",
        )
        (found,) = problems(path)
        assert "type mismatch" in found and "could take its place" not in found


class TestDescribe:
    def test_stages_json(self, capsys):
        assert main(["stages", "--json"]) == 0
        stages = {s["name"]: s for s in json.loads(capsys.readouterr().out)["stages"]}
        scale = stages["toy_scale"]
        assert scale["inputs"] == [{"name": "numbers", "type": "Numbers", "pinned": False}]
        assert stages["toy_compare"]["inputs"][1] == {"name": "baseline", "type": "Numbers", "pinned": True}
        factor = next(f for f in scale["config"] if f["name"] == "factor")
        assert factor["default"] == 2.0 and factor["bounds"] == "> 0"

    @pytest.mark.slow
    def test_schema_accepts_graph_files(self, capsys, chain):
        jsonschema = pytest.importorskip("jsonschema")
        import yaml

        assert main(["schema"]) == 0
        schema = json.loads(capsys.readouterr().out)
        jsonschema.validate(yaml.safe_load(chain.read_text()), schema)
        with pytest.raises(jsonschema.ValidationError):
            jsonschema.validate({"nodes": {"a": {"stage": "toy_scale", "config": {"factr": 1}}}}, schema)
        carried = {"nodes": {"t": {"stage": "toy_running_sum", "inputs": {"numbers": "t"}, "previous": {"previous": "t"}}}}
        jsonschema.validate(carried, schema)
        with pytest.raises(jsonschema.ValidationError):  # only an optional port can take the frame before's output
            jsonschema.validate({"nodes": {"t": {"stage": "toy_running_sum", "previous": {"numbers": "t"}}}}, schema)


class TestMetricsKey:
    GRAPH = "nodes:\n  make: {stage: toy_make, config: {n: 4}}\n  summary: {stage: toy_summary, inputs: {numbers: make}}\n"

    def test_the_named_node_summarises_the_run(self, tmp_path, cache_dir):
        from dagpipe import run

        named = load_graph(write(tmp_path / "g.yaml", self.GRAPH + "metrics: summary\n"))
        assert named.metrics == "summary" and run(named, cache=cache_dir).metrics["count"] == 4
        plain = load_graph(write(tmp_path / "p.yaml", self.GRAPH))
        assert plain.metrics is None and run(plain, cache=cache_dir).metrics is None  # no node called 'metrics'
        assert load_graph(write(tmp_path / "d.yaml", "extends: g.yaml\ndrop: [summary]\n")).metrics is None
        assert named.without(["summary"]).metrics is None

    def test_an_unknown_metrics_node_is_a_graph_error(self, tmp_path):
        found = problems(write(tmp_path / "g.yaml", self.GRAPH + "metrics: sumary\n"))
        assert any("'metrics' names an unknown node" in p and "did you mean 'summary'" in p for p in found), found
        assert any("must be the id" in p for p in problems(write(tmp_path / "h.yaml", self.GRAPH + "metrics: [summary]\n")))
        # a node whose output has no summary would leave every table without metrics, in silence
        assert any("has no summary" in p for p in problems(write(tmp_path / "m.yaml", self.GRAPH + "metrics: make\n")))


class TestOrder:
    """The order nodes run in: topological, and of the nodes whose inputs are made, the first in the file next;
    the same in every process (a target's order included: never a set's)."""

    WIDE = (
        "name: wide\nnodes:\n"
        + "".join(f"  m{i}: {{stage: toy_make, config: {{seed: {i}}}}}\n" for i in range(12))
        + ("  s: {stage: toy_add, inputs: {a: m7, b: m3}}\n")
    )

    def test_the_file_order_decides_among_ready_nodes(self, tmp_path):
        graph = load_graph(write(tmp_path / "g.yaml", CHAIN.replace("name: chain", "name: g")))
        assert graph.order() == ["make", "scale", "clip", "summary"]
        wide = load_graph(write(tmp_path / "wide.yaml", self.WIDE))
        assert wide.order(["s", "m5"]) == ["m3", "m5", "m7", "s"]

    def test_a_targets_order_is_the_same_in_every_process(self, tmp_path):
        import subprocess
        import sys

        path = write(tmp_path / "wide.yaml", self.WIDE)
        code = f"import dagpipe; print(dagpipe.load_graph({str(path)!r}).order(['s', 'm5', 'm9']))"
        orders = {
            subprocess.run(
                [sys.executable, "-c", code], capture_output=True, text=True, env={**os.environ, "PYTHONHASHSEED": str(seed)}, timeout=120
            ).stdout.strip()
            for seed in (1, 2, 3, 4)
        }
        assert orders == {"['m3', 'm5', 'm7', 'm9', 's']"}
