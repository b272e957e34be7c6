"""Nodes wired to the previous frame of a dataset (``previous:``): a state carried through a sequence."""

from __future__ import annotations

import numpy as np
import pytest

from dagpipe import load_graph
from dagpipe.errors import GraphError
from dagpipe.execution.executors import run_frames
from dagpipe.execution.runner import plan_frames
from dagpipe.model.dataset import expand_frames

SEQUENCE = """
name: sequence
nodes:
  make: {stage: toy_make, config: {sizes: [8, 16, 24]}}
  scale: {stage: toy_scale, inputs: {numbers: make}}
  total:
    stage: toy_running_sum
    inputs: {numbers: scale}
    previous: {previous: total}
outputs: [total]
"""


def _graph(tmp_path, text=SEQUENCE, name="sequence.yaml", **overrides):
    path = tmp_path / name
    path.write_text(text)
    return load_graph(path, overrides)


def _totals(graph, cache, **kwargs):
    frames = expand_frames(graph)
    result = run_frames(frames, cache, **kwargs)
    assert all(f.ok for f in result.frames), [f.error for f in result.frames]
    return result, [v for f in result.frames for v in f.result.output("total").values.tolist()]


def _expected(decay=1.0, sizes=(8, 16, 24), factor=2.0):
    total, out = 0.0, []
    for k, n in enumerate(sizes):
        values = np.random.default_rng(0).standard_normal(n).astype(np.float32) * np.float32(factor)
        total = decay * total + float(values.sum())
        out += [total, k + 1.0]
    return out


def test_each_frame_takes_the_previous_frames_state(tmp_path):
    _, totals = _totals(_graph(tmp_path), tmp_path / "cache")
    assert totals == pytest.approx(_expected())


def test_a_changed_state_parameter_reruns_only_the_state_nodes(tmp_path):
    cache = tmp_path / "cache"
    _totals(_graph(tmp_path), cache)
    result, totals = _totals(_graph(tmp_path, **{"total.decay": 0.5}), cache)
    assert totals == pytest.approx(_expected(decay=0.5))
    for frame in result.frames:
        assert frame.result.status == {"make": "cached", "scale": "cached", "total": "ran"}


def test_a_new_frame_costs_only_its_own_nodes(tmp_path):
    cache = tmp_path / "cache"
    _totals(_graph(tmp_path), cache)
    result, totals = _totals(_graph(tmp_path, **{"make.sizes": [8, 16, 24, 32]}), cache)
    assert totals == pytest.approx(_expected(sizes=(8, 16, 24, 32)))
    assert [set(f.result.status.values()) for f in result.frames] == [{"cached"}] * 3 + [{"ran"}]


def test_an_edit_upstream_in_one_frame_reruns_the_state_from_that_frame_on(tmp_path):
    cache = tmp_path / "cache"
    _totals(_graph(tmp_path), cache)
    result, totals = _totals(_graph(tmp_path, **{"make.sizes": [8, 17, 24]}), cache)
    assert totals == pytest.approx(_expected(sizes=(8, 17, 24)))
    assert [f.result.status["total"] for f in result.frames] == ["cached", "ran", "ran"]
    assert result.frames[2].result.status["scale"] == "cached"


@pytest.mark.slow
def test_workers_in_other_processes_carry_the_same_state(tmp_path):
    _, inline = _totals(_graph(tmp_path), tmp_path / "a")
    _, pooled = _totals(_graph(tmp_path), tmp_path / "b", executor="processes", workers=2)
    assert pooled == inline


def test_a_failed_frame_fails_the_frames_that_take_its_state(tmp_path):
    text = SEQUENCE.replace("inputs: {numbers: scale}", "inputs: {numbers: boom}").replace(
        "  total:", "  boom: {stage: toy_fail, inputs: {numbers: scale}, config: {only_size: 16}}\n  total:"
    )
    graph = _graph(tmp_path, text)
    result = run_frames(expand_frames(graph), tmp_path / "cache")
    assert [f.ok for f in result.frames] == [True, False, False]
    assert "takes 'total.numbers' of the previous frame 'n16', which failed" in result.frames[2].error
    assert result.exit_code == 1


def test_plan_follows_the_state_through_the_frames(tmp_path):
    cache = tmp_path / "cache"
    _totals(_graph(tmp_path), cache)
    planned = dict(plan_frames(expand_frames(_graph(tmp_path)), cache))
    assert {r.status for reports in planned.values() for r in reports} == {"cached"}
    planned = dict(plan_frames(expand_frames(_graph(tmp_path, **{"make.sizes": [9, 16, 24]})), cache))
    assert [r.status for r in planned["n16"]] == ["cached", "cached", "would run?"]
    assert "of the previous frame" in planned["n16"][2].reason


def test_a_single_frame_graph_gives_the_port_none(tmp_path):
    graph = _graph(tmp_path, **{"make.sizes": None})
    from dagpipe import run

    assert run(graph, cache=tmp_path / "cache").output("total").values[1] == 1.0


@pytest.mark.parametrize(
    "previous, message",
    [
        ("{numbers: total}", "input 'numbers' of stage 'toy_running_sum' is required"),
        ("{previous: nothing}", "no node 'nothing'"),
        ("{previus: total}", "unknown input port for stage 'toy_running_sum' (did you mean 'previous'?)"),
        ("{previous: make.sizes}", "node 'make' has no output 'sizes'"),
    ],
)
def test_bad_previous_wiring_is_refused_naming_the_node_and_port(tmp_path, previous, message):
    text = SEQUENCE.replace("previous: {previous: total}", f"previous: {previous}")
    with pytest.raises(GraphError) as caught:
        _graph(tmp_path, text)
    assert message in str(caught.value)
    assert "total" in str(caught.value) and "sequence.yaml" in str(caught.value)


def test_a_port_wired_twice_is_refused(tmp_path):
    text = SEQUENCE.replace("inputs: {numbers: scale}", "inputs: {numbers: scale, previous: scale}")
    with pytest.raises(GraphError, match="wired in 'inputs' too"):
        _graph(tmp_path, text)


def test_skipping_a_node_leaves_out_what_takes_its_previous_output(tmp_path):
    text = SEQUENCE.replace(
        "outputs: [total]", "  after_total: {stage: toy_scale, inputs: {numbers: scale}, previous: {}}\noutputs: [total]"
    )
    graph = _graph(tmp_path, text)
    assert "total" not in graph.without(["total"]).nodes
    assert graph.nodes["total"].previous["previous"].node == "total"
    assert graph.as_json()["nodes"][2]["previous"] == {"previous": "total.numbers"}


@pytest.mark.slow
def test_a_dask_cluster_carries_the_same_state(tmp_path):
    _, inline = _totals(_graph(tmp_path), tmp_path / "a")
    _, clustered = _totals(_graph(tmp_path), tmp_path / "b", executor="dask", workers=2)
    assert clustered == inline


def test_diff_compares_datasets_and_their_previous_wiring(tmp_path, capsys):
    from dagpipe.cli import main

    plain = tmp_path / "plain.yaml"
    plain.write_text(SEQUENCE.replace("    previous: {previous: total}\n", ""))
    carried = tmp_path / "sequence.yaml"
    carried.write_text(SEQUENCE)
    assert main(["diff", str(plain), str(carried), "--cache", str(tmp_path / "cache")]) == 0
    out = capsys.readouterr().out
    assert "total.previous <- total.numbers of the previous frame" in out


def test_bad_input_late_in_a_frame_keeps_the_state_the_next_frame_takes(tmp_path, caplog):
    # frame n16 is refused after its state was computed: its other entries are rolled back, the state stays for n24
    text = SEQUENCE.replace(
        "outputs: [total]", "  check: {stage: toy_check, inputs: {numbers: total}, config: {refuse: 2}}\noutputs: [total, check]"
    )
    graph = _graph(tmp_path, text)
    frames = expand_frames(graph)
    result = run_frames(frames, tmp_path / "cache")
    assert [f.ok for f in result.frames] == [True, False, True]
    assert "refused" in result.frames[1].error
    assert result.frames[2].result.output("total").values.tolist() == pytest.approx(_expected()[4:])
    assert "corrupt" not in caplog.text


def test_show_draws_the_edge_from_the_previous_frame_dashed(tmp_path):
    from dagpipe.presentation.show import render_text

    graph = expand_frames(_graph(tmp_path))[0].graph
    assert "n_total -.->|previous (previous frame)| n_total" in render_text(graph, {}, "mermaid")
    assert "style=dashed" in render_text(graph, {}, "dot")
