"""The paper-literal readings and their switches, at stage and graph level.

Each point of the paper-fidelity review has a regression test here: the
colour model's core (``core_from``), the adaptive bilateral's sigma_d
(``sigma_d_from``), the frame edge of erosion (``frame_edge``), and the
front ends on every version (``graphs/ablation_front_ends.yaml``). The
spatial consensus tests are with the other V6 operations in
``depth/test_v6_filters.py``.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

import dagpipe
from dagpipe.cli import main
from dagpipe.errors import InputError
from stages.depth import _bilateral, _local
from stages.depth.conversion import branch_crops
from stages.depth.denoise import AdaptiveBilateralConfig, adaptive_bilateral
from stages.io._mask_files import read_masks
from stages.masks.refine import ColorValidateConfig, ErodeConfig, color_validate, erode
from stages.types import MaskSet
from tests.conftest import ROOT

GRAPHS = ROOT / "graphs"
QUARTER = ["--set", "stereo.scale=0.25"]


class TestColourCore:
    @pytest.fixture(scope="class")
    @staticmethod
    def both(tmp_path_factory):
        """V4's colour validation run through the CLI with each core, on one cache."""
        root = tmp_path_factory.mktemp("core")
        masks = {}
        for core in ("original", "input"):
            out = root / core
            code = main(
                [
                    "run",
                    str(GRAPHS / "v4.yaml"),
                    *QUARTER,
                    "--set",
                    f"color_validate.core_from={core}",
                    "--target",
                    "color_validate",
                    "--cache",
                    str(root / "cache"),
                    "--out",
                    str(out),
                    "-q",
                ]
            )
            assert code == 0
            masks[core] = read_masks(out / "color_validate.json")[0]
        return masks, root / "cache"

    @pytest.mark.slow
    def test_cli_switch_is_honoured(self, both):
        masks, cache = both
        assert masks["original"].shape == masks["input"].shape and (masks["original"] != masks["input"]).any()
        for core in ("original", "input"):
            graph = dagpipe.load_graph(GRAPHS / "v4.yaml", {"stereo.scale": 0.25, "color_validate.core_from": core})
            result = dagpipe.run(graph, cache=cache, targets=["color_validate"])
            assert result.status["color_validate"] == "cached"  # the CLI ran this very config
            np.testing.assert_array_equal(result.output("color_validate").masks, masks[core])

    def test_core_comes_from_the_chosen_mask(self):
        from stages.masks._colour import color_validate as validate
        from stages.masks.refine import _lab

        refined, segmenter, stereo = _shaded_branches()
        lab = _lab(stereo.left)
        outs = {}
        for core in ("original", "input"):
            outs[core] = color_validate(ColorValidateConfig(core_radius=3, core_from=core), refined, stereo, segmenter).masks
            for k in range(2):
                source = segmenter.masks[k] if core == "original" else None
                np.testing.assert_array_equal(outs[core][k], validate(refined.masks[k], lab, core_radius=3, core_source=source)[0])
        # the eroded core has lost the shaded side, so the shaded pixels left in the mask are rejected
        assert outs["original"][0, 5:55, 12:14].all() and not outs["input"][0, 5:55, 12:14].any()
        other = segmenter.replace(np.roll(segmenter.masks, 20, axis=2))  # same ids, other masks
        with pytest.raises(InputError, match="outside the 'original' mask"):
            color_validate(ColorValidateConfig(), refined, stereo, other)
        with pytest.raises(InputError, match="px but the masks validated"):
            color_validate(
                ColorValidateConfig(),
                refined,
                stereo,
                MaskSet(np.zeros((2, 30, 30), bool), np.ones(2, np.float32), np.array([4, 9], np.int32)),
            )
        with pytest.raises(InputError, match="no mask with id 9"):
            color_validate(
                ColorValidateConfig(), refined, stereo, MaskSet(segmenter.masks[:1], np.ones(1, np.float32), np.array([4], np.int32))
            )

    def test_a_mask_mostly_rejected_is_loud(self, caplog):
        refined, segmenter, stereo = _shaded_branches()
        for core, warned in (("original", False), ("input", True)):  # mask 4 loses 2 of 18 columns with the eroded core
            caplog.clear()
            color_validate(ColorValidateConfig(core_radius=3, core_from=core, warn_rejected=0.1), refined, stereo, segmenter)
            assert ("rejected 11% of mask 4" in caplog.text and "try core_from: original" in caplog.text) == warned, caplog.text

    def test_v4_wires_the_segmenters_mask(self):
        graph = dagpipe.load_graph(GRAPHS / "v4.yaml")
        node = graph.nodes["color_validate"]
        assert node.config.core_from == "original" and str(node.inputs["original"]).startswith("score_filter")

    def test_original_core_without_the_input_is_loud(self):
        masks = np.zeros((1, 40, 40), dtype=bool)
        masks[0, 5:35, 10:30] = True
        stereo = _stereo((40, 40))
        with pytest.raises(InputError, match="original"):
            color_validate(ColorValidateConfig(), MaskSet(masks, np.ones(1, np.float32), np.ones(1, np.int32)), stereo)


def _shaded_branches():
    """Two segmenter masks (ids 4, 9) and their eroded versions on a grey image whose columns 5-13 are red;
    mask 4 covers columns 5-29 and keeps columns 12-13 of the red side after the erosion."""
    rng = np.random.default_rng(3)
    left = np.clip(128 + rng.normal(0, 3, (60, 60, 3)), 0, 255)
    left[:, 5:14] = np.clip([200, 40, 40] + rng.normal(0, 3, (60, 9, 3)), 0, 255)
    stereo = _stereo((60, 60))
    stereo = type(stereo)(left.astype(np.uint8), left.astype(np.uint8), stereo.calibration)
    original = np.zeros((2, 60, 60), dtype=bool)
    original[0, 5:55, 5:30], original[1, 5:55, 33:58] = True, True
    eroded = original.copy()
    eroded[:, :, :12] = False
    segmenter = MaskSet(original, np.ones(2, np.float32), np.array([4, 9], np.int32))
    return segmenter.replace(eroded), segmenter, stereo


def _stereo(shape: tuple[int, int]):
    from stages.types import Calibration, StereoPair

    rng = np.random.default_rng(0)
    left = rng.integers(0, 256, (*shape, 3), dtype=np.uint8)
    return StereoPair(left, left.copy(), Calibration(100.0, 100.0, shape[1] / 2, shape[0] / 2, 50.0))


def _branches(seed: int):
    """Two branches of depth with heavy-tailed noise, as BranchDepths, and a smoothed copy of them."""
    rng = np.random.default_rng(seed)
    depth = (1000.0 + rng.standard_t(2, (60, 80)) * 20.0).astype(np.float32)
    masks = np.zeros((2, 60, 80), dtype=bool)
    masks[0, 5:30, 5:70] = True
    masks[1, 35:55, 10:50] = True
    entering = branch_crops(depth, MaskSet(masks, np.ones(2, np.float32), np.array([3, 7], np.int32)))
    smoothed = entering.with_depths([_local.local_mad(z, m) for z, m in zip(entering.depths, entering.masks)])
    return entering, smoothed


class TestSigmaD:
    def test_entering_mad_by_default(self):
        entering, smoothed = _branches(0)
        out = adaptive_bilateral(AdaptiveBilateralConfig(), smoothed, entering)
        for k in range(len(smoothed)):
            sigma_d = _bilateral.branch_sigma_d(entering.depths[k], entering.masks[k], alpha_d=1.5)
            assert sigma_d > _bilateral.branch_sigma_d(smoothed.depths[k], smoothed.masks[k], alpha_d=1.5)
            expected = _bilateral.adaptive_bilateral(smoothed.depths[k], smoothed.masks[k], sigma_d=sigma_d)
            np.testing.assert_array_equal(out.depths[k], expected)

    def test_input_mad_when_chosen(self):
        entering, smoothed = _branches(1)
        chosen = adaptive_bilateral(AdaptiveBilateralConfig(sigma_d_from="input"), smoothed, entering)
        default = adaptive_bilateral(AdaptiveBilateralConfig(), smoothed, entering)
        for k in range(len(smoothed)):
            np.testing.assert_array_equal(chosen.depths[k], _bilateral.adaptive_bilateral(smoothed.depths[k], smoothed.masks[k]))
            assert not np.array_equal(chosen.depths[k], default.depths[k], equal_nan=True)

    def test_fixed_sigma_d_for_the_non_adaptive_ablation(self):
        entering, smoothed = _branches(3)
        out = adaptive_bilateral(AdaptiveBilateralConfig(sigma_d_mm=40.0), smoothed, entering)
        for k in range(len(smoothed)):
            np.testing.assert_array_equal(out.depths[k], _bilateral.adaptive_bilateral(smoothed.depths[k], smoothed.masks[k], sigma_d=40.0))

    def test_v6_wires_the_depth_entering_v6(self):
        node = dagpipe.load_graph(GRAPHS / "v6.yaml").nodes["adaptive_bilateral"]
        assert node.config.sigma_d_from == "entering" and str(node.inputs["entering"]).startswith("branch_depth")

    def test_dropping_it_keeps_the_filtered_depth_not_the_entering_one(self):
        graph = dagpipe.load_graph(GRAPHS / "v6.yaml").drop("adaptive_bilateral")
        for consumer in ("point_cloud", "metrics"):
            assert str(graph.nodes[consumer].inputs["branch_depths"]).startswith("guided_filter")

    def test_unwired_or_other_branches_are_loud(self):
        entering, smoothed = _branches(2)
        with pytest.raises(InputError, match="entering"):
            adaptive_bilateral(AdaptiveBilateralConfig(), smoothed)
        other = type(entering)(np.array([3, 8], np.int32), entering.boxes, entering.masks, entering.depths, entering.shape)
        with pytest.raises(InputError, match="ids differ"):
            adaptive_bilateral(AdaptiveBilateralConfig(), smoothed, other)
        fewer = [m.copy() for m in entering.masks]
        fewer[0][0, 0] = False  # the same ids and boxes, one pixel less: other masks
        shifted = type(entering)(entering.ids, entering.boxes, tuple(fewer), entering.depths, entering.shape)
        with pytest.raises(InputError, match="other masks"):
            adaptive_bilateral(AdaptiveBilateralConfig(), smoothed, shifted)


class TestFrameEdge:
    """A branch that leaves the image: erosion treats the frame as open (OpenCV's and scipy's erosions do)."""

    @staticmethod
    def _leaving() -> MaskSet:
        masks = np.zeros((1, 50, 80), dtype=bool)
        masks[0, 10:40, :50] = True  # 30 px thick, cut by the left edge
        return MaskSet(masks, np.ones(1, np.float32), np.ones(1, np.int32))

    def test_open_edge_keeps_the_branch_to_the_frame(self):
        from scipy import ndimage as ndi
        from skimage.morphology import disk

        masks = self._leaving()
        out = erode(ErodeConfig(radius=5), masks).masks[0]
        assert out[:, 0].any(), "the frame edge ate the branch's end"
        np.testing.assert_array_equal(out, ndi.binary_erosion(masks.masks[0], structure=disk(5), border_value=1))

    def test_background_edge_strips_a_band(self):
        masks = self._leaving()
        open_, closed = (erode(ErodeConfig(radius=5, frame_edge=e), masks).masks[0] for e in ("open", "background"))
        assert not closed[:, :5].any() and (open_ & ~closed).sum() > 0 and not (closed & ~open_).any()

    def test_graph_switch(self, tmp_path):
        graph = dagpipe.load_graph(GRAPHS / "v2.yaml", {"stereo.scale": 0.25, "erode.frame_edge": "background"})
        assert graph.nodes["erode"].config.frame_edge == "background"


class TestFrontEnds:
    SPEC = GRAPHS / "ablation_front_ends.yaml"

    def test_spec_validates_all_24(self, capsys):
        assert main(["validate", "--json", str(self.SPEC)]) == 0
        assert json.loads(capsys.readouterr().out)["valid"][0]["variants"] == 24

    def test_every_version_gets_every_front_end(self):
        from dagpipe.model.registry import registry
        from dagpipe.studies.ablate import expand, load_spec

        variants = {v.name: v.graph for v in expand(load_spec(self.SPEC), registry())}
        assert sorted(variants) == sorted(f"v{n}+{f}" for n in range(1, 7) for f in ("sgbm", "defom", "sam3", "defom_sam3"))
        for name, graph in variants.items():
            front = name.split("+")[1]
            assert graph.nodes["disparity"].stage.name == ("defom" if "defom" in front else "sgbm")
            assert graph.nodes["segment"].stage.name == ("sam3" if "sam3" in front else "scene_masks")
            version = dagpipe.load_graph(GRAPHS / f"{name.split('+')[0]}.yaml")
            assert set(graph.nodes) == set(version.nodes) - {"figures"} or set(graph.nodes) == set(version.nodes)

    @pytest.mark.slow
    def test_all_run_on_tiny_models(self, tmp_path, monkeypatch, capsys):
        """The shipped spec's front ends, with a tiny DEFOM and SAM3 given through the environment."""
        torch = pytest.importorskip("torch")
        safetensors_torch = pytest.importorskip("safetensors.torch")
        pytest.importorskip("transformers")
        from dagpipe.model.yamlsafe import safe_load
        from stages.disparity._defom.model import build_defom
        from stages.disparity._defom.weights import generated_state_dict
        from tests.stages.masks.test_sam3 import _tiny_sam3

        torch.set_num_threads(2)
        weights = tmp_path / "generated_vits.safetensors"
        safetensors_torch.save_file(generated_state_dict(build_defom("vits", device="meta")), str(weights))
        monkeypatch.setenv("DAGPIPE_DEFOM_CHECKPOINT", str(weights))
        monkeypatch.setenv("DAGPIPE_SAM3_MODEL", str(_tiny_sam3(tmp_path / "sam3", 50.0)))
        spec = safe_load(self.SPEC.read_text())
        spec["include"] = [str(GRAPHS / g) for g in spec["include"]]
        for edit in spec["across"]:  # the shipped edits; only DEFOM shrinks to the generated ViT-S
            disparity = edit.get("replace", {}).get("disparity")
            if disparity:
                disparity["config"] = {"encoder": "vits", "iters": 2, "scale_iters": 1}
        tiny = tmp_path / "tiny.yaml"
        tiny.write_text(json.dumps(spec))
        code = main(
            [
                "ablate",
                str(tiny),
                "--set",
                "stereo.scale=0.1",
                "--skip",
                "figures",
                "--cache",
                str(tmp_path / "cache"),
                "--out",
                str(tmp_path / "out"),
                "--json",
                "-q",
            ]
        )
        captured = capsys.readouterr()
        assert code == 0, captured.err
        rows = {r["name"]: r for r in json.loads(captured.out)["variants"]}
        assert len(rows) == 24
        for version in range(1, 7):
            by_front = {f: rows[f"v{version}+{f}"]["metrics"] for f in ("sgbm", "defom", "sam3", "defom_sam3")}
            assert by_front["sgbm"]["disparity_epe_px"] != by_front["defom"]["disparity_epe_px"]
            assert by_front["sam3"]["disparity_epe_px"] == by_front["sgbm"]["disparity_epe_px"]
            assert by_front["sam3"]["branches"] != by_front["sgbm"]["branches"]
        assert rows["v6+defom_sam3"]["ran"] > 0 and rows["v1+defom"]["cached"] > 0

    @pytest.mark.slow
    def test_without_weights_the_first_defom_variant_names_itself(self, tmp_path, monkeypatch, capsys):
        monkeypatch.delenv("DAGPIPE_DEFOM_CHECKPOINT", raising=False)
        monkeypatch.delenv("DAGPIPE_SAM3_MODEL", raising=False)
        code = main(
            [
                "ablate",
                str(self.SPEC),
                "--set",
                "stereo.scale=0.1",
                "--skip",
                "figures",
                "--cache",
                str(tmp_path / "c"),
                "--out",
                str(tmp_path / "o"),
                "-q",
            ]
        )
        err = capsys.readouterr().err
        assert code == 2 and "ablation_front_ends.yaml: variant 'v1+defom', node 'disparity', field 'checkpoint'" in err, err
        assert "DAGPIPE_DEFOM_CHECKPOINT" in err and "Traceback" not in err
