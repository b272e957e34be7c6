"""The DEFOM-Stereo backend of the disparity node, run through graphs."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")
safetensors_torch = pytest.importorskip("safetensors.torch")

from dagpipe.cli import main  # noqa: E402

ROOT = Path(__file__).resolve().parents[3]
GRAPH = ROOT / "graphs" / "v6_defom.yaml"
SMALL = ["--set", "stereo.scale=0.1", "--set", "disparity.encoder=vits", "--set", "disparity.iters=2", "--set", "disparity.scale_iters=1"]


@pytest.fixture(scope="module")
def weights(tmp_path_factory) -> dict[str, Path]:
    from stages.disparity._defom.model import build_defom
    from stages.disparity._defom.weights import generated_state_dict

    torch.set_num_threads(2)
    folder = tmp_path_factory.mktemp("weights")
    state = generated_state_dict(build_defom("vits", device="meta"))
    a = folder / "generated_vits.safetensors"
    safetensors_torch.save_file(state, str(a))
    b = folder / "generated_vits_wrapped.pth"
    torch.save({"model": {f"module.{k}": v * 1.001 if v.is_floating_point() else v for k, v in state.items()}}, b)
    wrong = folder / "wrong.safetensors"
    safetensors_torch.save_file({"not.a.defom.key": torch.zeros(3)}, str(wrong))
    return {"a": a, "b": b, "wrong": wrong}


def run(capsys, cache: Path, *args: str) -> tuple[int, dict | None, str]:
    code = main(["run", str(GRAPH), "--cache", str(cache), "-q", "--json", *SMALL, *args])
    captured = capsys.readouterr()
    return code, json.loads(captured.out) if code == 0 else None, captured.err


@pytest.mark.slow
class TestDefomStage:
    @pytest.mark.slow
    def test_end_to_end_and_checkpoint_changes_rerun_only_downstream(self, weights, tmp_path, capsys):
        cache = tmp_path / "cache"
        code, first, err = run(capsys, cache, "--set", f"disparity.checkpoint={weights['a']}")
        assert code == 0, err
        status = {s["id"]: s["status"] for s in first["stages"]}
        assert status["disparity"] == "ran" and first["metrics"]["branches_in"] > 0
        code, second, err = run(capsys, cache, "--set", f"disparity.checkpoint={weights['b']}")
        assert code == 0, err
        status = {s["id"]: s for s in second["stages"]}
        assert status["stereo"]["status"] == "cached" and status["segment"]["status"] == "cached"
        assert status["disparity"]["status"] == "ran" and "file in 'checkpoint' changed" in status["disparity"]["reason"]
        assert status["depth"]["status"] == "ran"

    @pytest.mark.slow
    def test_without_checkpoint_names_the_files(self, tmp_path, capsys):
        code, _, err = run(capsys, tmp_path / "cache")
        assert code == 2 and "defomstereo_vitl_sceneflow.pth" in err and "field 'checkpoint'" in err
        assert "Traceback" not in err

    @pytest.mark.slow
    def test_missing_and_wrong_checkpoints(self, weights, tmp_path, capsys):
        code, _, err = run(capsys, tmp_path / "cache", "--set", f"disparity.checkpoint={tmp_path / 'nope.pth'}")
        assert code == 2 and "nope.pth" in err and "file not found" in err
        code, _, err = run(capsys, tmp_path / "cache", "--set", f"disparity.checkpoint={weights['wrong']}")
        assert code == 2 and "wrong.safetensors" in err and "missing" in err and "unexpected" in err
        # the checkpoint came from --set: the message says so, not the graph file that defines the node
        assert err.startswith("error: --set, node 'disparity', field 'checkpoint'") and "v6_defom.yaml" not in err, err
        code, _, err = run(capsys, tmp_path / "cache", "--set", f"disparity.checkpoint={tmp_path}")
        assert code == 2 and "is a directory, not a checkpoint file" in err and "not found" not in err, err

    @pytest.mark.parametrize("name, content", [("big.pth", b"\x00" * 64), ("big.safetensors", b"not json at all")])
    def test_a_file_that_is_no_checkpoint_is_refused_before_it_is_hashed(self, tmp_path, capsys, name, content):
        import os

        path = tmp_path / name
        path.write_bytes(content)
        os.truncate(path, 100 << 30)  # 100 GB, sparse: hashing it would take a minute
        code, _, err = run(capsys, tmp_path / "cache", "--set", f"disparity.checkpoint={path}")
        assert code == 2 and name in err and "field 'checkpoint'" in err and "Traceback" not in err
        assert "not a torch checkpoint" in err or "not a safetensors file" in err
        assert not (tmp_path / "cache" / "files").exists()  # nothing was hashed

    def test_cpu_half_precision_is_refused(self, weights, tmp_path, capsys):
        code, _, err = run(
            capsys,
            tmp_path / "cache",
            "--set",
            f"disparity.checkpoint={weights['a']}",
            "--set",
            "disparity.device=cpu",
            "--set",
            "disparity.precision=bf16",
        )
        assert code == 2 and "field 'precision'" in err


@pytest.mark.slow
def test_sgbm_graphs_and_help_do_not_import_torch():
    code = (
        "import sys\n"
        "from dagpipe.cli import main\n"
        "main(['--help']) if False else None\n"
        "import dagpipe\n"
        "g = dagpipe.load_graph(sys.argv[1], {'stereo.scale': 0.1})\n"
        "dagpipe.run(g, cache=sys.argv[2])\n"
        "g = dagpipe.load_graph(sys.argv[3])\n"
        "assert 'torch' not in sys.modules, 'torch was imported'\n"
    )
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        subprocess.run([sys.executable, "-c", code, str(ROOT / "graphs" / "v6.yaml"), tmp, str(GRAPH)], check=True, cwd=ROOT)
    out = subprocess.run([sys.executable, "-X", "importtime", "-m", "dagpipe", "--help"], capture_output=True, text=True, cwd=ROOT)
    assert " torch" not in out.stderr
