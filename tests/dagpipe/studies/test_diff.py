"""dagpipe diff: what differs between two graph files, two run directories or two variants of an ablation."""

from __future__ import annotations

import json

import pytest

from dagpipe.cli import main
from dagpipe.studies.diff import diff, load_side
from tests.conftest import write

BASE = """
name: pipe
nodes:
  make: {stage: toy_make, config: {n: 200}}
  scale: {stage: toy_scale, inputs: {numbers: make}, config: {factor: 3}}
  metrics: {stage: toy_boxes, inputs: {numbers: scale}}
outputs: [metrics]
"""

# scale's factor changed, make's stage replaced, a node added in front of metrics
OTHER = """
name: pipe
nodes:
  make: {stage: toy_range, config: {stop: 200}}
  scale: {stage: toy_scale, inputs: {numbers: make}, config: {factor: 5}}
  again: {stage: toy_scale, inputs: {numbers: scale}, config: {factor: 2}}
  metrics: {stage: toy_boxes, inputs: {numbers: again}}
outputs: [metrics]
"""

SPEC = """
name: spec
base: base.yaml
variants:
  - {name: no_scale, drop: [scale]}
sweeps:
  - {scale.factor: [4]}
"""


def test_graph_files_stages_config_and_wiring(tmp_path, capsys):
    a, b = write(tmp_path / "base.yaml", BASE), write(tmp_path / "other.yaml", OTHER)
    result = diff(load_side(str(a), tmp_path / "cache"), load_side(str(b), tmp_path / "cache"))
    assert result.added == [("again", "toy_scale")] and not result.dropped
    assert result.replaced == [("make", "toy_make", "toy_range")]
    assert result.config == [("scale", "factor", 3.0, 5.0)]
    assert result.rewired == [("metrics", "numbers", "scale.numbers", "again.numbers")]
    assert result.metrics_unknown == ["base", "other"]  # nothing ran: nothing is computed to compare
    assert not (tmp_path / "cache" / "entries").exists()
    assert main(["diff", str(a), str(b), "--cache", str(tmp_path / "cache")]) == 0
    printed = capsys.readouterr().out
    assert "scale.factor: 3 -> 5" in printed and "added again (toy_scale)" in printed and "make: toy_make -> toy_range" in printed


def test_run_directories_give_the_metrics_that_moved(tmp_path, capsys):
    graph = write(tmp_path / "base.yaml", BASE)
    cache = str(tmp_path / "cache")
    for name, factor in (("three", 3), ("four", 4)):
        assert main(["run", str(graph), "--cache", cache, "--out", str(tmp_path / name), "-q", "--set", f"scale.factor={factor}"]) == 0
    capsys.readouterr()
    assert main(["diff", str(tmp_path / "three"), str(tmp_path / "four"), "--json"]) == 0
    found = json.loads(capsys.readouterr().out)
    assert found["config"] == [{"node": "scale", "field": "factor", "a": 3.0, "b": 4.0}]
    mean = next(m for m in found["metrics"] if m["metric"] == "mean")
    assert mean["b"] == pytest.approx(mean["a"] * 4 / 3, rel=1e-5) and found["summary"] == "scale.factor: 3 -> 4"
    # the same graph against itself: nothing differs, every metric compared
    same = diff(load_side(str(tmp_path / "three")), load_side(str(tmp_path / "three")))
    assert same.same_graph and not same.metrics and same.unchanged_metrics >= 1
    # a graph file's metrics come from the cache once it has run
    assert diff(load_side(str(graph), cache), load_side(str(tmp_path / "four"))).metrics[0][0] == "mean"


def test_ablation_variants(tmp_path, capsys):
    write(tmp_path / "base.yaml", BASE)
    spec = write(tmp_path / "spec.yaml", SPEC)
    result = diff(load_side(f"{spec}@base"), load_side(f"{spec}@no_scale"))
    assert result.dropped == [("scale", "toy_scale")] and result.rewired == [("metrics", "numbers", "scale.numbers", "make.numbers")]
    assert diff(load_side(f"{spec}@base"), load_side(f"{spec}@factor=4")).summary() == "scale.factor: 3 -> 4"
    # a variant the spec does not have: one clear error naming the file and the variants it has
    assert main(["diff", f"{spec}@base", f"{spec}@no_scal"]) != 0
    error = capsys.readouterr().err
    assert "no variant 'no_scal'" in error and "no_scale" in error and str(spec) in error and "Traceback" not in error


def test_missing_side_is_a_clear_error(tmp_path, capsys):
    assert main(["diff", str(tmp_path / "nothing.yaml"), str(tmp_path / "nothing.yaml")]) != 0
    error = capsys.readouterr().err
    assert "nothing.yaml" in error and "Traceback" not in error


@pytest.mark.parametrize(
    "content", ["[]", '"str"', "null", '{"stages": [1]}', '{"metrics": "x"}', '{"stages": [{"id": "a", "config": 3}]}']
)
def test_a_run_json_that_is_not_a_record_is_named(tmp_path, capsys, content):
    for side in ("a", "b"):
        (tmp_path / side).mkdir()
        (tmp_path / side / "run.json").write_text(content if side == "a" else '{"stages": [], "metrics": {}}')
    code = main(["diff", str(tmp_path / "a"), str(tmp_path / "b")])
    err = capsys.readouterr().err
    assert code == 2 and "not a run's record" in err and "run.json" in err
    assert "internal error" not in err and "Traceback" not in err
