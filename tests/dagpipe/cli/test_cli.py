"""Command-line conventions: --version, JSON errors, pipes, text DAGs, specs in validate, overrides in ablate."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

import dagpipe
from dagpipe.cli import main
from tests.conftest import ROOT, write
from tests.dagpipe.model.test_graph_files import CHAIN


@pytest.fixture
def chain(tmp_path: Path) -> Path:
    return write(tmp_path / "chain.yaml", CHAIN)


def cli(*args: str) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.Popen(
        [sys.executable, "-m", "dagpipe", *args], cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def test_version(capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["--version"])
    assert exit_.value.code == 0 and capsys.readouterr().out.strip() == f"dagpipe {dagpipe.__version__}"


class TestJsonErrors:
    """Under --json an error is still one JSON object on stdout, for scripts."""

    def error(self, capsys, *args: str) -> tuple[int, dict]:
        code = main(list(args))
        out = capsys.readouterr().out
        return code, json.loads(out)["error"]

    def test_graph_error_names_file_node_and_field(self, chain, tmp_path, capsys):
        code, error = self.error(capsys, "run", str(chain), "--json", "--cache", str(tmp_path / "c"), "--set", "scale.factr=2")
        assert code == 2 and error["kind"] == "graph"
        assert (error["file"], error["node"], error["field"]) == ("--set", "scale", "factr")
        assert "did you mean 'factor'" in error["message"] and len(error["problems"]) == 1

    @pytest.mark.slow
    def test_input_error(self, tmp_path, capsys):
        from tests.test_reliability import make_inputs

        graph = make_inputs(tmp_path / "inputs")
        (tmp_path / "inputs" / "left.png").write_text("not an image")
        code, error = self.error(capsys, "run", str(graph), "--json", "-q", "--cache", str(tmp_path / "c"))
        assert code == 2 and error["kind"] == "input" and error["node"] == "stereo" and error["field"] == "left"
        assert error["file"].endswith("left.png") and error["graph"].endswith("graph.yaml")

    def test_usage_and_stage_failure(self, chain, tmp_path, capsys):
        code, error = self.error(capsys, "run", str(chain), "--json", "--workers", "2")
        assert code == 2 and error["kind"] == "usage" and "--workers needs" in error["message"]
        failing = write(tmp_path / "fail.yaml", CHAIN + "  boom: {stage: toy_fail, inputs: {numbers: make}}\n")
        code, error = self.error(capsys, "run", str(failing), "--json", "-q", "--cache", str(tmp_path / "c"))
        assert code == 1 and error["kind"] == "stage" and error["node"] == "boom" and error["stage"] == "toy_fail"


@pytest.mark.slow
def test_a_reader_that_stops_early_ends_the_command_quietly():
    proc = cli("stages")
    proc.stdout.close()  # as `dagpipe stages | head -0` does, before anything is written
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 141 and err == "", err  # as a process SIGPIPE ended: not all was written


class TestShow:
    def test_json(self, chain, tmp_path, capsys):
        assert main(["show", str(chain), "--json", "--cache", str(tmp_path / "c")]) == 0
        shown = json.loads(capsys.readouterr().out)
        assert [n["id"] for n in shown["nodes"]] == ["make", "scale", "clip", "summary"]
        scale = shown["nodes"][1]
        assert scale["stage"] == "toy_scale" and scale["inputs"] == {"numbers": "make.numbers"} and scale["config"]["factor"] == 3
        assert {n["status"] for n in shown["nodes"]} == {"would run", "would run?"}

    @pytest.mark.parametrize(
        "format, first, edge",
        [("mermaid", "flowchart LR", "n_make -->|numbers| n_scale"), ("dot", 'digraph "chain" {', '"make" -> "scale"')],
    )
    def test_text_goes_to_stdout(self, chain, tmp_path, capsys, format, first, edge, monkeypatch):
        monkeypatch.chdir(tmp_path)
        dagpipe.run(dagpipe.load_graph(chain), cache=tmp_path / "c")
        assert main(["show", str(chain), "--format", format, "--cache", str(tmp_path / "c")]) == 0
        text = capsys.readouterr().out
        assert text.splitlines()[0] == first and edge in text
        assert "#4c9be8" in text  # coloured: every node ran in the last run
        assert not (tmp_path / "graph.png").exists()


def test_options_are_spelled_out(chain, capsys):
    assert main(["validate", str(chain), "--js"]) == 2  # not taken for --json
    assert "unrecognized arguments: --js" in capsys.readouterr().err
    assert main(["validate", str(chain), "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == {"valid": [{"file": str(chain), "kind": "graph", "nodes": 4}]}


@pytest.mark.slow
def test_validate_takes_the_readme_glob(capsys):
    """`dagpipe validate graphs/*.yaml`: graph files and ablation specs alike."""
    paths = sorted(str(p) for p in (ROOT / "graphs").glob("*.yaml"))
    assert main(["validate", *paths]) == 0
    err = capsys.readouterr().err
    assert "ablation_v6.yaml: ok (ablation spec, 13 variants)" in err and "v6.yaml: ok (21 nodes)" in err


def test_ablate_set_applies_to_every_variant(tmp_path, capsys):
    write(
        tmp_path / "base.yaml",
        "name: base\nnodes:\n  make: {stage: toy_make, config: {n: 16}}\n"
        "  scale: {stage: toy_scale, inputs: {numbers: make}, config: {factor: 3}}\n  metrics: {stage: toy_summary, inputs: {numbers: scale}}\n",
    )
    spec = write(
        tmp_path / "spec.yaml",
        "name: s\nbase: base.yaml\nvariants:\n  - {name: no_scale, drop: [scale]}\nsweeps:\n  - {scale.factor: [2, 5]}\n",
    )
    args = ["ablate", str(spec), "--cache", str(tmp_path / "c"), "--out", str(tmp_path / "o"), "--json", "-q"]
    assert main([*args, "--set", "make.n=4", "--set", "scale.factor=7"]) == 0
    sums = {r["name"]: r["metrics"]["sum"] for r in json.loads(capsys.readouterr().out)["variants"]}
    counts_ok = main([*args, "--set", "make.n=4"]) == 0
    assert counts_ok and all(r["metrics"]["count"] == 4 for r in json.loads(capsys.readouterr().out)["variants"])
    # --set changed the base; the sweep still varies what it set
    assert sums["base"] == pytest.approx(sums["no_scale"] * 7, rel=1e-5)
    assert sums["factor=2"] == pytest.approx(sums["no_scale"] * 2, rel=1e-5) and sums["factor=5"] == pytest.approx(
        sums["no_scale"] * 5, rel=1e-5
    )
    assert main(["ablate", str(spec), "--cache", str(tmp_path / "c"), "--set", "nosuch.n=4"]) == 2
    assert "node 'nosuch'" in capsys.readouterr().err
