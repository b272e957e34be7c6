from __future__ import annotations

import json
from pathlib import Path

import pytest

from dagpipe.cli import main
from dagpipe.errors import GraphError
from dagpipe.model.registry import registry
from dagpipe.studies.spec import expand, load_spec
from tests.conftest import write
from tests.dagpipe.model.test_graph_files import CHAIN


@pytest.fixture
def chain(tmp_path: Path) -> Path:
    return write(tmp_path / "chain.yaml", CHAIN)


SPEC = """
name: toy_ablation
base: chain.yaml
include: [chain.yaml]
variants:
  - {name: no_clip, drop: [clip]}
  - {name: clip_to_scale, replace: {clip: {stage: toy_scale, config: {factor: 0.5}}}}
sweeps:
  - {scale.factor: [3, 4], make.n: [16, 32]}
"""


class TestExpansion:
    def test_variants(self, chain, tmp_path):
        spec = load_spec(write(tmp_path / "spec.yaml", SPEC))
        variants = {v.name: v for v in expand(spec, registry())}
        assert list(variants) == [
            "chain",
            "base",
            "no_clip",
            "clip_to_scale",
            "factor=3,n=16",
            "factor=3,n=32",
            "factor=4,n=16",
            "factor=4,n=32",
        ]
        dropped = variants["no_clip"].graph
        assert "clip" not in dropped.nodes and str(dropped.nodes["summary"].inputs["numbers"]) == "scale.numbers"
        assert variants["clip_to_scale"].graph.nodes["clip"].stage.name == "toy_scale"
        assert variants["factor=4,n=32"].changes == ("scale.factor=4", "make.n=32")
        assert variants["factor=4,n=32"].graph.nodes["make"].config.n == 32

    def test_invalid_spec_fails_before_anything_runs(self, chain, tmp_path, capsys):
        bad = write(
            tmp_path / "bad.yaml",
            "base: chain.yaml\nvariants:\n  - {name: typo, set: {scale.factr: 2}}\n  - {name: gone, drop: [nothing]}\n"
            "sweeps:\n  - {clip.limit: [1, -1]}\n",
        )
        cache = tmp_path / "cache"
        assert main(["ablate", str(bad), "--cache", str(cache), "-q"]) == 2
        err = capsys.readouterr().err
        assert "variant 'typo'" in err and "field 'factr'" in err and "did you mean 'factor'" in err
        assert "variant 'gone'" in err and "node 'nothing'" in err
        assert "variant 'limit=-1'" in err and "field 'limit'" in err
        assert not cache.exists()

    def test_variants_whose_names_would_share_a_folder_are_refused(self, chain, tmp_path, capsys):
        spec = write(
            tmp_path / "s.yaml",
            "base: chain.yaml\nvariants:\n  - {name: 'tau 2.5', set: {scale.factor: 2.5}}\n  - {name: tau_2.5, set: {scale.factor: 5}}\n",
        )
        assert main(["ablate", str(spec), "--cache", str(tmp_path / "cache"), "--out", str(tmp_path / "out"), "-q"]) == 2
        err = capsys.readouterr().err
        assert "variants 'tau 2.5' and 'tau_2.5' would write to one folder, 'tau_2.5'" in err and "field 'name'" in err
        assert not (tmp_path / "out").exists()

    def test_a_set_that_the_scenes_set_too_is_refused(self, chain, tmp_path, capsys):
        spec = write(tmp_path / "s.yaml", "base: chain.yaml\nscenes: {node: make, seeds: [0, 1], set: {n: 16}}\n")
        assert main(["ablate", str(spec), "--cache", str(tmp_path / "cache"), "--set", "make.seed=7", "--set", "scale.factor=3", "-q"]) == 2
        err = capsys.readouterr().err
        assert "--set make.seed is set by the spec's scenes too" in err and "scale.factor" not in err

    def test_spec_needs_a_base(self, tmp_path):
        with pytest.raises(GraphError, match="base"):
            load_spec(write(tmp_path / "s.yaml", "variants: [{drop: [x]}]\n"))


class TestAblateRuns:
    def test_each_distinct_computation_runs_once(self, chain, tmp_path, capsys):
        spec = write(tmp_path / "spec.yaml", SPEC)
        cache, out = tmp_path / "cache", tmp_path / "out"
        assert main(["ablate", str(spec), "--cache", str(cache), "--out", str(out), "--json", "-q"]) == 0
        rows = json.loads(capsys.readouterr().out)["variants"]
        variants = expand(load_spec(spec), registry())
        import dagpipe

        distinct = {key for v in variants for key in dagpipe.run(v.graph, cache=tmp_path / "probe").keys.values()}
        assert sum(r["ran"] for r in rows) == len(distinct)
        assert len(rows) == 8 and rows[1]["name"] == "base"
        assert (out / "ablation.csv").read_text().startswith("name,changes")
        assert "| name | changes |" in (out / "ablation.md").read_text()
        assert main(["ablate", str(spec), "--cache", str(cache), "--out", str(out), "--json", "-q"]) == 0
        assert sum(r["ran"] for r in json.loads(capsys.readouterr().out)["variants"]) == 0

    @pytest.mark.slow
    @pytest.mark.parametrize("executor", ["processes", "dask"])
    def test_variants_side_by_side_on_workers_as_on_one(self, chain, tmp_path, capsys, executor):
        """The variants are frames of one scheduler run: on a process pool or a Dask cluster they run side by
        side, with the same metrics as one after another, and a computation they share still runs once."""
        if executor == "dask":
            pytest.importorskip("distributed")
        spec = write(tmp_path / "spec.yaml", SPEC)
        assert main(["ablate", str(spec), "--cache", str(tmp_path / "serial"), "--out", str(tmp_path / "a"), "--json", "-q"]) == 0
        serial = json.loads(capsys.readouterr().out)["variants"]
        command = ["ablate", str(spec), "--cache", str(tmp_path / "parallel"), "--out", str(tmp_path / "b"), "--json", "-q"]
        assert main([*command, "--executor", executor, "--workers", "2"]) == 0
        parallel = json.loads(capsys.readouterr().out)["variants"]
        assert [r["name"] for r in parallel] == [r["name"] for r in serial]
        assert [r["metrics"] for r in parallel] == [r["metrics"] for r in serial]
        assert sum(r["ran"] for r in parallel) == sum(r["ran"] for r in serial)  # each distinct key computed once
        assert (tmp_path / "b" / "ablation.md").read_text().split("| seconds |")[0] == (tmp_path / "a" / "ablation.md").read_text().split(
            "| seconds |"
        )[0]

    def test_a_failing_variant_stops_the_ablation_with_its_error(self, chain, tmp_path, capsys):
        spec = write(
            tmp_path / "spec.yaml",
            "base: chain.yaml\nvariants:\n  - {name: broken, set: {make.n: 3}, replace: {clip: {stage: toy_fail}}}\n",
        )
        assert main(["ablate", str(spec), "--cache", str(tmp_path / "c"), "--out", str(tmp_path / "o"), "-q"]) == 1
        assert "variant 'broken': node 'clip' (stage 'toy_fail') failed: RuntimeError: boom" in capsys.readouterr().err

    def test_shipped_specs_expand(self):
        root = Path(__file__).resolve().parents[3] / "graphs"
        names = [v.name for v in expand(load_spec(root / "ablation_v6.yaml"), registry())]
        assert len(names) == 1 + 5 + 4 + 3
        assert [v.name for v in expand(load_spec(root / "versions.yaml"), registry())] == [f"v{i}" for i in range(1, 7)]
