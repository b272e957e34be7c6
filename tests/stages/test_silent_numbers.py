"""Inputs that used to give wrong numbers with exit 0: each is now a warning that names the fix, or a refusal."""

from __future__ import annotations

import logging

import cv2
import numpy as np
import pytest

from stages.depth.conversion import BranchDepthConfig, branch_crops, branch_depth
from stages.depth.denoise import MadGlobalConfig, mad_global
from stages.metrics.scores import MetricsConfig, metrics, right_view
from stages.types import Depth, Disparity, GroundTruth, MaskSet


def _one_mask(shape, rows, cols, branch_id=3) -> MaskSet:
    mask = np.zeros((1, *shape), bool)
    mask[0, rows, cols] = True
    return MaskSet(mask, np.ones(1, np.float32), np.array([branch_id], np.int32))


class TestReplacementShare:
    def test_global_mad_over_two_surfaces_says_how_much_it_replaced(self, caplog):
        """The paper's rule cascades on a mask over two surfaces: each round's smaller MAD flags more."""
        rng = np.random.default_rng(0)
        depth = np.full((40, 40), np.nan, np.float32)
        depth[:, :22] = 1000 + rng.normal(0, 3, (40, 22))  # the branch
        depth[:, 22:] = 2500 + rng.normal(0, 300, (40, 18))  # the background the mask also covers
        branches = branch_crops(depth, _one_mask((40, 40), slice(None), slice(None)))
        with caplog.at_level(logging.WARNING):
            out = mad_global(MadGlobalConfig(), branches)
        replaced = float((out.depths[0] != branches.depths[0]).mean())
        assert replaced > 0.3
        assert f"mad_global replaced {100 * replaced:.0f}% of branch 3's depth pixels" in caplog.text
        assert "raise tau_mad or lower max_rounds" in caplog.text and "check the mask and the disparity" in caplog.text

    def test_a_branch_with_a_few_outliers_is_not_warned_of(self, caplog):
        rng = np.random.default_rng(1)
        depth = (1000 + rng.normal(0, 3, (30, 30))).astype(np.float32)
        depth[::7, ::7] = 4000.0
        with caplog.at_level(logging.WARNING):
            mad_global(MadGlobalConfig(), branch_crops(depth, _one_mask((30, 30), slice(None), slice(None))))
        assert "replaced" not in caplog.text


class TestTruthOfTheOtherView:
    def test_the_right_views_truth_given_as_the_lefts_is_said(self, caplog):
        from stages.disparity._sgbm import sgbm_disparity
        from stages.samples._scene import render_forest_scene

        scene = render_forest_scene(scale=0.25, supersample=1)
        estimate = sgbm_disparity(scene.left, scene.right, num_disparities=32, block_size=5, mode="sgbm_3way")
        right = (scene.calibration["fx"] * scene.calibration["baseline_mm"] / scene.depth_right_mm).astype(np.float32)
        empty = branch_crops(
            scene.depth_mm, MaskSet(np.zeros((0, *scene.depth_mm.shape), bool), np.zeros(0, np.float32), np.zeros(0, np.int32))
        )
        for truth, wrong in ((scene.disparity, False), (right, True)):
            caplog.clear()
            with caplog.at_level(logging.WARNING):
                metrics(
                    MetricsConfig(),
                    empty,
                    GroundTruth(scene.depth_mm, truth, np.zeros((0, *truth.shape), bool), []),
                    disparity=Disparity(estimate),
                )
            assert ("right image's disparity (Middlebury's disp1)" in caplog.text) is wrong

    def test_right_view_moves_each_pixel_by_its_disparity_the_nearer_winning(self):
        d = np.array([[np.nan, 1.0, 2.0, 1.0, np.nan]], np.float32)
        # x=1 (d 1) lands at 0; x=2 (d 2) at 0 too, and wins; x=3 (d 1) at 2
        np.testing.assert_array_equal(right_view(d), [[2.0, np.nan, 1.0, np.nan, np.nan]])


class TestMasksWithoutDepth:
    def test_a_mask_in_the_matchers_left_band_is_said(self, caplog):
        depth = np.full((30, 80), 1500.0, np.float32)
        depth[:, :24] = np.nan  # the band a 24-disparity search cannot match
        with caplog.at_level(logging.WARNING):
            branch_depth(BranchDepthConfig(), Depth(depth), _one_mask((30, 80), slice(5, 20), slice(2, 30), branch_id=7))
        assert "mask 7: 79% of its 420 px have no depth" in caplog.text and "the left 24 px" in caplog.text
        assert "lower num_disparities" in caplog.text
        caplog.clear()
        with caplog.at_level(logging.WARNING):
            branch_depth(BranchDepthConfig(), Depth(depth), _one_mask((30, 80), slice(5, 20), slice(30, 60)))
        assert "no depth" not in caplog.text


@pytest.mark.slow
def test_a_void_border_in_a_label_png_stops_the_run(tmp_path, capsys):
    """0 background, 255 around the objects (Pascal VOC): not one more branch with exit 0."""
    from dagpipe.cli import main
    from tests.conftest import ROOT

    labels = np.zeros((540, 960), np.uint8)
    labels[200:300, 100:800] = 255
    labels[205:295, 105:795] = 1
    cv2.imwrite(str(tmp_path / "voc.png"), labels)
    argv = [
        "run",
        str(ROOT / "graphs" / "v1.yaml"),
        "--stage",
        "segment=masks_from_file",
        "--set",
        f"segment.path={tmp_path / 'voc.png'}",
        "--set",
        "stereo.scale=0.5",
        "--set",
        "stereo.supersample=1",
        "--target",
        "segment",
        "--cache",
        str(tmp_path / "c"),
        "-q",
    ]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "node 'segment'" in err and "field 'ignore_labels'" in err and "Pascal VOC's void" in err and "Traceback" not in err
    assert main([*argv, "--set", "segment.ignore_labels=[0, 255]"]) == 0


@pytest.mark.parametrize(
    "palette, indices",
    [
        ([0, 0, 0, 255, 255, 255], np.eye(4, dtype=np.uint8)),  # 1-bit: black, white
        ([255, 255, 255, 0, 0, 0], 1 - np.eye(4, dtype=np.uint8)),  # white first: the index is not the meaning
        (
            [0, 0, 0, 128, 128, 128, 255, 255, 255],
            np.eye(4, dtype=np.uint8) * 2 + np.fliplr(np.eye(4, dtype=np.uint8)),
        ),  # Middlebury's grey levels
    ],
)
def test_a_palette_nonocc_mask_is_read_by_its_colours(tmp_path, palette, indices):
    from PIL import Image

    from stages.io._disparity_files import read_nonocc

    image = Image.fromarray(indices, mode="P")
    image.putpalette(palette)
    image.save(tmp_path / "nocc.png", bits=1 if len(palette) == 6 else 8)
    assert read_nonocc(tmp_path / "nocc.png", field="truth_nonocc").tolist() == np.eye(4, dtype=bool).tolist()
