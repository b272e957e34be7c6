"""Tests of the DEFOM-Stereo implementation against the official model's outputs.

The reference pair and outputs in ``tests/data/defom`` were computed by the
official code with weights generated from the key names; loading the same
generated weights must reproduce them to 1e-2 px.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

torch = pytest.importorskip("torch")
safetensors_torch = pytest.importorskip("safetensors.torch")

import torch.nn.functional as F  # noqa: E402
from torch import nn  # noqa: E402

from stages.disparity._defom.corr import CorrelationVolume  # noqa: E402
from stages.disparity._defom.encoders import depth_anything_size  # noqa: E402
from stages.disparity._defom.model import build_defom, defom_disparity, imagenet_buffers  # noqa: E402
from stages.disparity._defom.weights import generated_state_dict, load_checkpoint, load_into  # noqa: E402

REFERENCE = Path(__file__).resolve().parents[2] / "data" / "defom"  # see its README.md
TOLERANCE_PX = 1e-2


@pytest.fixture(scope="module", autouse=True)
def _threads():
    previous = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(previous)


@pytest.fixture(scope="module")
def reference():
    return safetensors_torch.load_file(str(REFERENCE / "reference_vits_io.safetensors"))


@pytest.fixture(scope="module")
def vits():
    model = build_defom("vits")
    return load_into(model, generated_state_dict(model))


@pytest.fixture(scope="module")
def reference_context(vits, reference):
    with torch.inference_mode():
        return vits.prepare(reference["left"].float(), reference["right"].float())


def _manifest(encoder):
    return json.loads((REFERENCE / f"manifest_{encoder}.json").read_text())


def _hwc(image_nchw):
    return image_nchw[0].permute(1, 2, 0).numpy()


@pytest.mark.slow
class TestBuildDefom:
    @pytest.mark.slow
    @pytest.mark.parametrize("encoder", ["vits", "vitl"])
    def test_state_dict_equals_manifest(self, encoder):
        manifest = _manifest(encoder)
        state = build_defom(encoder, device="meta").state_dict()
        assert list(state) == list(manifest)
        for key, tensor in state.items():
            assert list(tensor.shape) == manifest[key]["shape"], key
            assert str(tensor.dtype).removeprefix("torch.") == manifest[key]["dtype"], key

    def test_parameter_count_matches_official(self):
        model = build_defom("vits", device="meta")
        assert sum(p.numel() for p in model.parameters()) == 43_290_177

    @pytest.mark.slow
    def test_eval_mode_and_normalisation_buffers(self, vits):
        assert not vits.training
        assert torch.equal(vits.mean, imagenet_buffers()["mean"])
        assert torch.allclose(vits.std.flatten(), torch.tensor([58.395, 57.12, 57.375]))

    @pytest.mark.slow
    def test_vitl_forward_shapes_on_meta(self):
        model = build_defom("vitl", device="meta")
        x = torch.zeros(1, 3, 97, 131, device="meta")
        ctx = model.prepare(x, x)
        assert ctx.init_disp.shape == (1, 1, 32, 40)
        assert model.refine(ctx, 2, 1).shape == (1, 1, 97, 131)

    def test_bad_encoder_raises(self):
        with pytest.raises(ValueError, match="encoder.*'vitg'"):
            build_defom("vitg")


@pytest.mark.slow
class TestDefomStereo:
    @pytest.mark.slow
    def test_initial_disparity_matches_official(self, reference_context, reference):
        err = (reference_context.init_disp - reference["init_disp"]).abs().max().item()
        assert err <= TOLERANCE_PX

    @pytest.mark.slow
    @pytest.mark.parametrize(("iters", "scale_iters"), [(4, 2), (8, 4)])
    def test_disparity_matches_official(self, vits, reference_context, reference, iters, scale_iters):
        with torch.inference_mode():
            disp = vits.refine(reference_context, iters, scale_iters)
        expected = reference[f"disp_iters{iters}_scale{scale_iters}"]
        assert disp.shape == expected.shape
        assert (disp - expected).abs().max().item() <= TOLERANCE_PX

    @pytest.mark.slow
    def test_odd_size_is_padded_centred_and_unpadded(self, vits, reference):
        left = reference["left"][..., 50:147, 60:191].float()
        right = reference["right"][..., 50:147, 60:191].float()
        before = left.clone()
        with torch.inference_mode():
            ctx = vits.prepare(left, right)
            disp = vits.refine(ctx, 2, 1)
        assert ctx.padding == (14, 15, 15, 16)
        assert ctx.init_disp.shape == (1, 1, 32, 40)
        assert disp.shape == (1, 1, 97, 131)
        assert torch.isfinite(disp).all()
        assert torch.equal(left, before)

    def test_bad_iterations_raise(self, vits, reference_context):
        with pytest.raises(ValueError, match="iters.*0"):
            vits.refine(reference_context, 0, 0)
        with pytest.raises(ValueError, match="scale_iters.*-1"):
            vits.refine(reference_context, 2, -1)

    def test_mismatched_inputs_raise(self, vits):
        with pytest.raises(ValueError, match="left and right"):
            vits.prepare(torch.zeros(1, 3, 32, 32), torch.zeros(1, 3, 32, 64))


class TestCorrelationVolume:
    @staticmethod
    def _grid_sample_rows(volume, x):
        # reference: the zero-padded, corner-aligned grid_sample reading of each row
        rows, width = volume.shape
        grid = torch.stack([2 * x / (width - 1) - 1, torch.zeros_like(x)], dim=-1)
        return F.grid_sample(volume.view(rows, 1, 1, width), grid.view(rows, -1, 1, 2), align_corners=True).view(rows, -1)

    def test_lookups_match_grid_sample(self):
        gen = torch.Generator().manual_seed(0)
        left, right = torch.randn(2, 1, 8, 3, 10, generator=gen)
        disp = torch.rand(1, 1, 3, 10, generator=gen) * 16 - 3  # reaches past both row ends
        vol = CorrelationVolume(left, right, levels=2, radius=4, scales=(0.5, 1.0, 2.0), scale_radius=2)

        full = torch.einsum("nchx,nchy->nhxy", left, right).reshape(30, 10) / math.sqrt(8)
        half = full.view(30, 5, 2).mean(-1)
        cols = torch.arange(10.0).repeat(3)[:, None]
        d = disp.reshape(30, 1)
        k4, k2 = torch.arange(-4.0, 5.0), torch.arange(-2.0, 3.0)
        expected = torch.cat([self._grid_sample_rows(full, cols - d + k4), self._grid_sample_rows(half, (cols - d) / 2 + k4)], dim=1)
        got = vol.displacement(disp).permute(0, 2, 3, 1).reshape(30, -1)
        assert torch.allclose(got, expected, atol=1e-5)

        scaled = torch.cat([self._grid_sample_rows(full, cols - s * d + k2) for s in (0.5, 1.0, 2.0)], dim=1)
        got = vol.scaled(disp).permute(0, 2, 3, 1).reshape(30, -1)
        assert torch.allclose(got, scaled, atol=1e-5)

    def test_float32_under_autocast(self):
        gen = torch.Generator().manual_seed(1)
        left, right = torch.randn(2, 1, 16, 2, 12, generator=gen)
        disp = torch.rand(1, 1, 2, 12, generator=gen) * 6
        kwargs = dict(levels=2, radius=4, scales=(0.5, 1.0), scale_radius=2)
        plain = CorrelationVolume(left, right, **kwargs).displacement(disp)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            mixed = CorrelationVolume(left.bfloat16(), right.bfloat16(), **kwargs).displacement(disp)
        assert mixed.dtype == torch.float32
        exact = CorrelationVolume(left.bfloat16().float(), right.bfloat16().float(), **kwargs).displacement(disp)
        assert torch.equal(mixed, exact)
        assert torch.allclose(mixed, plain, atol=0.1)

    def test_far_outside_row_reads_zero(self):
        f = torch.ones(1, 4, 1, 6)
        vol = CorrelationVolume(f, f, levels=1, radius=1, scales=(1.0,), scale_radius=1)
        assert torch.all(vol.displacement(torch.full((1, 1, 1, 6), 100.0)) == 0)


class TestDepthAnythingSize:
    def test_rounds_up_to_patches(self):
        assert depth_anything_size(64, 80) == (224, 280)
        assert depth_anything_size(8, 9) == (28, 42)

    def test_caps_the_longer_side(self):
        assert depth_anything_size(900, 1000) == (2422, 2688)
        assert depth_anything_size(1000, 900) == (2688, 2422)


class TestGeneratedStateDict:
    LAYOUT = {
        "b.num_batches_tracked": {"shape": [], "dtype": "int64"},
        "mean": {"shape": [1, 3, 1, 1], "dtype": "float32"},
        "b.running_mean": {"shape": [64], "dtype": "float32"},
        "b.running_var": {"shape": [64], "dtype": "float32"},
        "conv.bias": {"shape": [64], "dtype": "float32"},
        "ls1.gamma": {"shape": [64], "dtype": "float32"},
        "conv.weight": {"shape": [16, 4, 3, 3], "dtype": "float32"},
        "pos_embed": {"shape": [1, 5, 8], "dtype": "float32"},
    }

    @staticmethod
    def _u(key, n):
        digest = hashlib.sha256(key.encode()).digest()
        raw = np.random.PCG64(int.from_bytes(digest[:8], "little")).random_raw(n)
        return (raw >> 11) * 2.0**-53 * 2 - 1

    def test_rules_in_order(self):
        sd = generated_state_dict(self.LAYOUT)
        assert sd["b.num_batches_tracked"].dtype == torch.int64 and sd["b.num_batches_tracked"].item() == 0
        assert torch.equal(sd["mean"], imagenet_buffers()["mean"])
        assert sd["b.running_mean"].abs().max() < 0.1
        assert 1.0 <= sd["b.running_var"].min() and sd["b.running_var"].max() < 1.5
        assert sd["conv.bias"].abs().max() < 0.02
        assert (sd["ls1.gamma"] - 1).abs().max() < 0.1
        expected = math.sqrt(3 / 36) * self._u("conv.weight", 576).reshape(16, 4, 3, 3)
        assert torch.equal(sd["conv.weight"], torch.from_numpy(expected.astype(np.float32)))
        expected = 0.02 * math.sqrt(3) * self._u("pos_embed", 40).reshape(1, 5, 8)
        assert torch.equal(sd["pos_embed"], torch.from_numpy(expected.astype(np.float32)))
        assert all(t.dtype == torch.float32 for k, t in sd.items() if k != "b.num_batches_tracked")

    def test_each_tensor_depends_only_on_its_key(self, tmp_path):
        reordered = dict(reversed(list(self.LAYOUT.items())))
        path = tmp_path / "manifest.json"
        path.write_text(json.dumps(reordered))
        a, b = generated_state_dict(self.LAYOUT), generated_state_dict(path)
        assert set(a) == set(b) and all(torch.equal(a[k], b[k]) for k in a)

    def test_module_and_manifest_agree(self):
        model = nn.Sequential(nn.Conv2d(3, 8, 3), nn.BatchNorm2d(8))
        layout = {k: {"shape": list(t.shape), "dtype": str(t.dtype)[6:]} for k, t in model.state_dict().items()}
        a, b = generated_state_dict(model), generated_state_dict(layout)
        assert list(a) == list(b) and all(torch.equal(a[k], b[k]) for k in a)

    def test_bad_manifest_raises(self, tmp_path):
        with pytest.raises(ValueError, match="shape"):
            generated_state_dict({"w.weight": {"size": [3]}})
        with pytest.raises(FileNotFoundError, match="nope.json"):
            generated_state_dict(tmp_path / "nope.json")


class _NotATensor:
    pass


class TestLoadCheckpoint:
    @pytest.fixture
    def state(self):
        return {"conv.weight": torch.arange(6.0).view(2, 3), "conv.bias": torch.ones(2)}

    @pytest.mark.parametrize(
        ("suffix", "wrap"),
        [
            (".pth", "plain"),
            (".pt", "model"),
            (".pth", "state_dict"),
            (".pth", "module."),
            (".pt", "module._orig_mod."),
        ],
    )
    def test_torch_files_unwrapped_and_stripped(self, tmp_path, state, suffix, wrap):
        if wrap in ("model", "state_dict"):
            saved = {wrap: state, "epoch": torch.tensor(3)}
        else:
            prefix = "" if wrap == "plain" else wrap
            saved = {prefix + k: v for k, v in state.items()}
        path = tmp_path / f"ckpt{suffix}"
        torch.save(saved, path)
        loaded = load_checkpoint(path)
        assert list(loaded) == list(state) and all(torch.equal(loaded[k], state[k]) for k in state)

    def test_safetensors(self, tmp_path, state):
        path = tmp_path / "ckpt.safetensors"
        safetensors_torch.save_file({"module." + k: v for k, v in state.items()}, str(path))
        loaded = load_checkpoint(path)
        assert set(loaded) == set(state) and all(torch.equal(loaded[k], state[k]) for k in state)

    def test_missing_file(self, tmp_path):
        with pytest.raises(FileNotFoundError, match="absent.pth"):
            load_checkpoint(tmp_path / "absent.pth")

    @pytest.mark.parametrize("name", ["junk.pth", "junk.safetensors"])
    def test_not_a_checkpoint(self, tmp_path, name):
        path = tmp_path / name
        path.write_bytes(b"this is not a checkpoint")
        with pytest.raises(ValueError, match=name):
            load_checkpoint(path)

    def test_arbitrary_objects_are_not_unpickled(self, tmp_path):
        path = tmp_path / "evil.pth"
        torch.save({"w": _NotATensor()}, path)
        with pytest.raises(ValueError, match="evil.pth") as caught:
            load_checkpoint(path)
        # what to convert to, never torch's advice to load with weights_only=False (running the file's code)
        message = str(caught.value)
        assert "weights_only" not in message and "trust the source" not in message
        assert "_NotATensor" in message and "state_dict()" in message and "safetensors" in message

    def test_non_tensor_values_and_bad_suffix(self, tmp_path):
        path = tmp_path / "list.pth"
        torch.save([torch.ones(1)], path)
        with pytest.raises(ValueError, match="state dict"):
            load_checkpoint(path)
        other = tmp_path / "weights.bin"
        other.write_bytes(b"")
        with pytest.raises(ValueError, match="weights.bin"):
            load_checkpoint(other)


class TestLoadInto:
    def test_loads_values(self):
        model = nn.Linear(3, 2)
        state = {"weight": torch.ones(2, 3), "bias": torch.zeros(2)}
        assert load_into(model, state) is model
        assert torch.equal(model.weight, state["weight"])

    def test_reports_missing_unexpected_and_shapes(self):
        model = nn.Sequential(*(nn.Linear(2, 2) for _ in range(12)))
        state = {"0.weight": torch.ones(3, 2), "extra.weight": torch.ones(1)}
        before = model[0].weight.detach().clone()
        with pytest.raises(ValueError) as info:
            load_into(model, state)
        message = str(info.value)
        assert "23 missing" in message and "0.bias" in message and "..." in message
        assert "11.bias" not in message
        assert "1 unexpected key(s): extra.weight" in message
        assert "0.weight: checkpoint (3, 2) vs model (2, 2)" in message
        assert torch.equal(model[0].weight, before)


class TestDefomDisparity:
    @pytest.mark.slow
    def test_max_size_resizes_and_rescales(self, vits, reference):
        left, right = _hwc(reference["left"]), _hwc(reference["right"])
        small = [cv2.resize(x, (160, 128), interpolation=cv2.INTER_AREA) for x in (left, right)]
        kwargs = dict(iters=2, scale_iters=1, device="cpu", precision="float32")
        coarse = defom_disparity(vits, *small, **kwargs)
        assert not np.isnan(coarse).any()
        disp = defom_disparity(vits, left, right, max_size=160, **kwargs)
        expected = cv2.resize(coarse, (320, 256), interpolation=cv2.INTER_LINEAR) * 2
        assert disp.shape == (256, 320)
        assert np.allclose(disp, expected, atol=1e-4, equal_nan=True)

    @pytest.mark.slow
    def test_is_model_output_with_nan_where_not_positive(self, vits):
        # a negative disp-head bias drives part of the field below zero
        model = copy.deepcopy(vits)
        with torch.no_grad():
            model.update_block.disp_head.conv2.bias.fill_(-3.0)
        rng = np.random.default_rng(0)
        left, right = rng.integers(0, 256, (2, 40, 56, 3), dtype=np.uint8)
        with torch.inference_mode():
            raw = model(*(torch.from_numpy(x).permute(2, 0, 1)[None].float() for x in (left, right)), 1, 0)
        raw = raw[0, 0].numpy()
        assert (raw <= 0).any() and (raw > 0).any()
        before = left.copy()
        disp = defom_disparity(model, left, right, iters=1, scale_iters=0, device="cpu", precision="float32")
        assert disp.dtype == np.float32 and disp.shape == (40, 56)
        assert np.array_equal(left, before)
        assert np.array_equal(np.isnan(disp), raw <= 0)
        assert np.array_equal(disp[raw > 0], raw[raw > 0])

    @pytest.mark.slow
    def test_bfloat16_autocast_stays_close_to_float32(self, vits):
        img = np.random.default_rng(1).integers(0, 256, (40, 56, 3), dtype=np.uint8)
        kwargs = dict(iters=2, scale_iters=1, device="cpu")
        full = defom_disparity(vits, img, img, precision="float32", **kwargs)
        half = defom_disparity(vits, img, img, precision="bfloat16", **kwargs)
        assert half.shape == (40, 56) and half.dtype == np.float32
        assert not np.isnan(full).any() and not np.isnan(half).any()
        # bf16 keeps 8 mantissa bits: ~0.4 px here on a ~20 px field
        assert np.abs(half - full).max() < 2.0

    @pytest.mark.parametrize(
        ("change", "match"),
        [
            ({"left_uint8_hwc": np.zeros((8, 8, 3), np.float32)}, "left_uint8_hwc.*float32"),
            ({"right_uint8_hwc": np.zeros((8, 9, 3), np.uint8)}, r"right_uint8_hwc.*\(8, 9, 3\)"),
            ({"iters": 0}, "iters.*0"),
            ({"scale_iters": -2}, "scale_iters.*-2"),
            ({"precision": "fp64"}, "precision.*fp64"),
            ({"max_size": 8}, "max_size.*8"),
            ({"device": "meta"}, "device meta"),
        ],
    )
    def test_bad_parameters_raise(self, vits, change, match):
        args = {
            "left_uint8_hwc": np.zeros((8, 8, 3), np.uint8),
            "right_uint8_hwc": np.zeros((8, 8, 3), np.uint8),
            "iters": 1,
            "scale_iters": 1,
            "device": "cpu",
            "precision": "float32",
            "max_size": None,
        } | change
        left, right = args.pop("left_uint8_hwc"), args.pop("right_uint8_hwc")
        with pytest.raises(ValueError, match=match):
            defom_disparity(vits, left, right, **args)
