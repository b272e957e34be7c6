"""The stage wrappers: formulas, invariants and input errors."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from dagpipe.cli import main
from dagpipe.errors import InputError
from stages.depth.conversion import branch_crops, disparity_to_depth
from stages.geometry.pointcloud import PointCloudConfig, back_project, point_cloud
from stages.masks.segment import ScoreFilterConfig, score_filter
from stages.metrics.scores import MetricsConfig, metrics
from stages.types import Calibration, MaskSet, StereoPair
from tests.conftest import write

CALIB = Calibration(fx=1000.0, fy=900.0, cx=50.0, cy=40.0, baseline_mm=60.0, doffs=2.0)


class TestDepth:
    def test_triangulation_and_invalid(self):
        d = np.array([[10.0, 0.0, np.nan, -3.0, 0.5]], dtype=np.float32)
        z = disparity_to_depth(d, CALIB, min_disparity=0.6)
        assert z[0, 0] == pytest.approx(1000.0 * 60.0 / 12.0)
        assert np.isnan(z[0, 1:]).all()


class TestBackProjection:
    def test_pinhole_formulas(self):
        u, v, z = np.array([50.0, 150.0]), np.array([40.0, 0.0]), np.array([1000.0, 2000.0])
        p = back_project(u, v, z, CALIB)
        np.testing.assert_allclose(p[0], [0.0, 0.0, 1000.0])
        np.testing.assert_allclose(p[1], [(150 - 50) * 2000 / 1000, (0 - 40) * 2000 / 900, 2000.0], rtol=1e-6)

    def test_point_cloud_stage_uses_valid_mask_pixels_and_left_colours(self):
        depth = np.full((20, 30), 1500.0, np.float32)
        depth[5, 5] = np.nan
        masks = np.zeros((2, 20, 30), bool)
        masks[0, 2:8, 3:9] = True
        masks[1, 10:12, 20:25] = True
        left = np.random.default_rng(0).integers(0, 255, (20, 30, 3), dtype=np.uint8)
        pair = StereoPair(left, left, CALIB)
        bd = branch_crops(depth, MaskSet(masks, np.ones(2, np.float32), np.array([4, 9], np.int32)))
        clouds = point_cloud(PointCloudConfig(), bd, pair)
        assert clouds.points.shape == (36 - 1 + 10, 3)
        assert set(np.unique(clouds.branch)) == {4, 9}
        first = clouds.branch == 4
        np.testing.assert_array_equal(np.sort(clouds.colors[first][:, 0]), np.sort(left[2:8, 3:9][..., 0][~np.isnan(depth[2:8, 3:9])]))


class TestMetrics:
    def test_hand_computation(self):
        depth = np.full((10, 10), np.nan, np.float32)
        masks = np.zeros((3, 10, 10), bool)
        masks[0, 0:2, 0:2] = True
        depth[0:2, 0:2] = [[1000, 1010], [1020, np.nan]]
        masks[1, 5, 5] = masks[1, 8, 8] = True  # two components, no valid depth
        bd = branch_crops(depth, MaskSet(masks, np.ones(3, np.float32), np.arange(3, dtype=np.int32)))
        values = metrics(MetricsConfig(), bd).values
        b0, b1, b2 = values["branches"]
        assert b0["pixels"] == 3 and b0["mask_pixels"] == 4 and b0["components"] == 1
        assert b0["sigma_z_mm"] == pytest.approx(np.std([1000, 1010, 1020]))
        assert b0["range_mm"] == 20 and b0["median_z_mm"] == 1010
        assert b1["pixels"] == 0 and b1["components"] == 2 and b1["sigma_z_mm"] is None
        assert b2["pixels"] == 0 and b2["components"] == 0
        assert values["total_pixels"] == 3 and values["branches_kept"] == 1
        assert values["avg_sigma_z_mm"] == pytest.approx(b0["sigma_z_mm"])

    def test_no_masks(self):
        bd = branch_crops(np.zeros((4, 4), np.float32), MaskSet(np.zeros((0, 4, 4), bool), np.zeros(0, np.float32), np.zeros(0, np.int32)))
        values = metrics(MetricsConfig(), bd).values
        assert values["branches"] == [] and values["avg_sigma_z_mm"] is None and values["total_pixels"] == 0

    def test_record_groups_appear_with_their_inputs(self):
        from stages.types import BranchGeometry, BranchRecord

        depth = np.full((10, 10), 1000.0, np.float32)
        masks = np.zeros((2, 10, 10), bool)
        masks[0, 0:3, 0:3] = masks[1, 6:9, 6:9] = True
        bd = branch_crops(depth, MaskSet(masks, np.ones(2, np.float32), np.arange(2, dtype=np.int32)))
        statistics = ["id", "pixels", "mask_pixels", "components", "sigma_z_mm", "range_mm", "median_z_mm", "depth_box_mm"]
        assert [list(b) for b in metrics(MetricsConfig(), bd).values["branches"]] == [statistics] * 2
        # with geometry: the measurements and their reason follow; a branch the geometry did not see is "not measured"
        geometry = BranchGeometry((BranchRecord(0, 9, distance_mm=1000.0),))
        measured, unseen = metrics(MetricsConfig(), bd, geometry=geometry).values["branches"]
        assert list(measured) == statistics + list(BranchRecord.MEASURES) + ["geometry_reason"]
        assert measured["distance_mm"] == 1000.0 and measured["geometry_reason"] is None
        assert unseen["geometry_reason"] == "not measured" and unseen["distance_mm"] is None


class TestScoreFilter:
    def test_strictly_above_threshold_and_ids_kept(self):
        masks = MaskSet(np.ones((3, 2, 2), bool), np.array([0.7, 0.71, 0.2], np.float32), np.array([0, 1, 2], np.int32))
        kept = score_filter(ScoreFilterConfig(), masks)
        assert kept.ids.tolist() == [1] and len(kept) == 1


def _pair(tmp_path: Path, left_shape=(40, 60, 3), right_shape=(40, 60, 3)) -> tuple[Path, Path]:
    rng = np.random.default_rng(1)
    left, right = tmp_path / "left.png", tmp_path / "right.png"
    cv2.imwrite(str(left), rng.integers(0, 255, left_shape, dtype=np.uint8))
    cv2.imwrite(str(right), rng.integers(0, 255, right_shape, dtype=np.uint8))
    return left, right


def _files_graph(tmp_path: Path, extra: str = "") -> Path:
    return write(
        tmp_path / "files.yaml",
        f"""
extends: {Path(__file__).resolve().parents[2] / "graphs" / "v1.yaml"}
nodes:
  stereo: {{stage: stereo_files, config: {{left: left.png, right: right.png, fx: 500, cx: 30, cy: 20, baseline_mm: 60}}}}
  disparity: {{config: {{num_disparities: 16}}}}
  segment: {{stage: masks_from_file, inputs: {{stereo: stereo.pair}}, config: {{path: masks.npz}}}}
{extra}""",
    )


class TestInputErrors:
    """Bad inputs exit with status 2, name node, field and file, and leave the cache as it was."""

    def run(self, graph: Path, cache: Path, capsys, *sets: str) -> str:
        args = ["run", str(graph), "--cache", str(cache), "-q"]
        for s in sets:
            args += ["--set", s]
        assert main(args) == 2
        err = capsys.readouterr().err
        assert "Traceback" not in err
        return err

    def test_files_graph_runs(self, tmp_path, capsys):
        _pair(tmp_path)
        np.savez(tmp_path / "masks.npz", masks=np.ones((1, 40, 60), bool), scores=np.array([0.9]))
        assert main(["run", str(_files_graph(tmp_path)), "--cache", str(tmp_path / "c"), "-q", "--out", str(tmp_path / "o")]) == 0
        assert json.loads((tmp_path / "o" / "metrics.json").read_text())["branches_in"] == 1

    def test_missing_image(self, tmp_path, capsys):
        np.savez(tmp_path / "masks.npz", masks=np.ones((1, 40, 60), bool))
        err = self.run(_files_graph(tmp_path), tmp_path / "c", capsys)
        assert "node 'stereo'" in err and "field 'left'" in err and "left.png" in err

    def test_size_mismatch(self, tmp_path, capsys):
        _pair(tmp_path, right_shape=(41, 60, 3))
        np.savez(tmp_path / "masks.npz", masks=np.ones((1, 40, 60), bool))
        err = self.run(_files_graph(tmp_path), tmp_path / "c", capsys)
        assert "node 'stereo'" in err and "differ" in err

    def test_masks_of_wrong_size(self, tmp_path, capsys):
        _pair(tmp_path)
        np.savez(tmp_path / "masks.npz", masks=np.ones((1, 30, 60), bool))
        err = self.run(_files_graph(tmp_path), tmp_path / "c", capsys)
        assert "node 'segment'" in err and "masks.npz" in err

    def test_non_positive_baseline_and_focal_length(self, tmp_path, capsys):
        _pair(tmp_path)
        np.savez(tmp_path / "masks.npz", masks=np.ones((1, 40, 60), bool))
        graph = _files_graph(tmp_path)
        err = self.run(graph, tmp_path / "c", capsys, "stereo.baseline_mm=0")
        assert "node 'stereo'" in err and "field 'baseline_mm'" in err
        err = self.run(graph, tmp_path / "c", capsys, "stereo.fx=-5")
        assert "field 'fx'" in err

    def test_input_error_is_an_input_error(self):
        from stages.io.sources import StereoFilesConfig, stereo_files

        with pytest.raises(InputError, match="left"):
            stereo_files(StereoFilesConfig())


class TestTruthMetrics:
    """Ground-truth metrics on a hand-built case whose answers are known."""

    def build(self):
        from stages.types import SceneTruth

        h, w = 20, 20
        true = np.zeros((1, h, w), bool)
        true[0, 5:10, 2:18] = True  # 80 px bar at 1000 mm
        gt_depth = np.full((h, w), 3000.0, np.float32)
        gt_depth[0:3] = np.nan  # sky
        gt_depth[true[0]] = 1000.0
        depth = np.full((h, w), np.nan, np.float32)
        depth[5:10, 2:18] = 1010.0
        depth[4, 2:18] = 2990.0  # contamination by the background, true depth 3000
        depth[2, 2:18] = 500.0  # contamination by sky, no true depth
        masks = np.zeros((2, h, w), bool)
        masks[0, 2, 2:18] = masks[0, 4:10, 2:18] = True
        masks[1, 5:10, 2:18] = True
        proposals = MaskSet(masks, np.ones(2, np.float32), np.arange(2, dtype=np.int32))
        truth = SceneTruth(
            depth_mm=gt_depth,
            disparity=gt_depth,
            instance_masks=true,
            branches=[{"id": 0, "thin": True}],
            proposals=proposals,
            proposal_instance=np.array([0, 0], np.int32),
        )
        return branch_crops(depth, proposals), truth

    def test_errors_contamination_recall_connected(self):
        branches, truth = self.build()
        values = metrics(MetricsConfig(), branches, truth).values
        grown, exact = values["branches"]
        assert grown["gt_pixels"] == 96 and grown["gt_branch_pixels"] == 80
        # over the mask: the background row counts at the background's true depth (2990 against 3000)
        assert grown["gt_mask_mae_mm"] == pytest.approx(10.0) and grown["gt_mask_rmse_mm"] == pytest.approx(10.0)
        assert grown["gt_mask_median_error_mm"] == pytest.approx(10.0)
        # over the true branch's pixels: 10 mm too far on every one, so no spread
        assert grown["gt_branch_mae_mm"] == pytest.approx(10.0) and grown["gt_branch_median_error_mm"] == pytest.approx(10.0)
        assert grown["gt_branch_error_sd_mm"] == pytest.approx(0.0, abs=1e-9)
        assert grown["contamination"] == pytest.approx(32 / 112)
        assert grown["recall"] == 1.0 and grown["skeleton_coverage"] == 1.0
        # the sky row is a second piece of the mask, but an island off the branch: the branch is whole
        assert grown["mask_connected"] is False and grown["branch_connected"] is True
        assert exact["contamination"] == 0.0 and exact["branch_connected"] is exact["mask_connected"] is True
        assert values["avg_contamination"] == pytest.approx(16 / 112)
        assert values["thin_branches"] == 2 and values["thin_branches_connected"] == 2 and values["thin_masks_connected"] == 1

    def test_the_branch_and_the_mask_errors_part_where_pixels_show_another_surface(self):
        """A mask that keeps the background scores its selection in gt_mask_*, not in gt_branch_*."""
        branches, truth = self.build()
        depth = np.full((20, 20), np.nan, np.float32)
        depth[5:10, 2:18] = 1000.0  # the branch measured exactly
        depth[4, 2:18] = 1000.0  # the background row given the branch's depth, as a matcher fattens an edge
        values = metrics(MetricsConfig(), branch_crops(depth, truth.proposals), truth).values
        grown = values["branches"][0]
        assert grown["gt_branch_mae_mm"] == 0.0 and grown["gt_mask_mae_mm"] == pytest.approx(16 * 2000 / 96)

    def test_a_branch_cut_in_two_is_not_connected(self):
        branches, truth = self.build()
        cut = np.zeros((1, 20, 20), bool)
        cut[0, 5:10, 2:9] = cut[0, 5:10, 11:18] = True  # a gap of 2 px: more than the coverage tolerance misses
        values = metrics(
            MetricsConfig(coverage_tolerance_px=1),
            branch_crops(np.full((20, 20), 1000.0, np.float32), MaskSet(cut, np.ones(1, np.float32), np.zeros(1, np.int32))),
            truth,
        ).values
        assert values["branches"][0]["skeleton_coverage"] >= 0.8
        assert values["branches"][0]["branch_connected"] is False and values["branches"][0]["mask_connected"] is False

    def test_a_broken_branch_is_not_connected(self):

        branches, truth = self.build()
        half = np.zeros((1, 20, 20), bool)
        half[0, 5:10, 2:8] = True
        broken = branch_crops(np.full((20, 20), 1000.0, np.float32), MaskSet(half, np.ones(1, np.float32), np.zeros(1, np.int32)))
        values = metrics(MetricsConfig(), broken, truth).values
        assert values["branches"][0]["skeleton_coverage"] <= 0.6
        assert values["branches"][0]["branch_connected"] is False


class TestDisparityErrors:
    """EPE, bad-1/2/3, KITTI's D1 and density against hand-computed values."""

    def test_hand_computed(self):
        from stages.metrics._truth import disparity_errors

        truth = np.array([[10.0, 10.0, 100.0, 100.0, np.nan], [10.0, 10.0, 100.0, 100.0, 50.0]], np.float32)
        estimate = np.array([[10.5, 11.5, 104.0, 106.0, 3.0], [12.5, np.nan, 100.0, 100.0, np.nan]], np.float32)
        errors = disparity_errors(estimate, truth)
        # the holes are filled as KITTI does (12.5, the smaller neighbour; 100, the row's last estimate), then
        # every known pixel counts: errors 0.5, 1.5, 4, 6 and 2.5, 2.5, 0, 0, 50
        assert errors["pixels"] == 9 and errors["density"] == pytest.approx(7 / 9)
        assert errors["epe_px"] == pytest.approx(67 / 9)
        assert errors["bad1"] == pytest.approx(6 / 9) and errors["bad2"] == pytest.approx(5 / 9) and errors["bad3"] == pytest.approx(3 / 9)
        # D1: above 3 px AND above 5 % of the truth: 4 px of 100 is 4 % (not an outlier), 6 px is 6 %, 50 of 50 is 100 %
        assert errors["d1"] == pytest.approx(2 / 9)
        # over the 7 pixels the matcher estimated, unfilled: 0.5, 1.5, 4, 6, 2.5, 0, 0
        assert errors["valid_epe_px"] == pytest.approx(14.5 / 7) and errors["valid_bad3"] == pytest.approx(2 / 7)
        assert errors["valid_d1"] == pytest.approx(1 / 7)
        noc = disparity_errors(estimate, truth, np.array([[True] * 5, [False] * 5]))
        assert noc["pixels"] == 4 and noc["density"] == 1.0 and noc["epe_px"] == pytest.approx(12 / 4) and noc["d1"] == pytest.approx(1 / 4)

    def test_background_fill(self):
        from stages.metrics._truth import fill_background

        holes = np.array([[np.nan, 5, np.nan, np.nan, 9, np.nan], [np.nan] * 6, [1, np.nan, 3, np.nan, np.nan, np.nan]], np.float32)
        np.testing.assert_array_equal(fill_background(holes), [[5, 5, 5, 5, 9, 9], [1, 1, 3, 3, 3, 3], [1, 1, 3, 3, 3, 3]])
        assert np.isnan(fill_background(np.full((2, 2), np.nan, np.float32))).all()

    def test_a_filled_map_of_another_size_is_refused(self):
        from stages.metrics._truth import disparity_errors, fill_background

        estimate, truth = np.ones((4, 5), np.float32), np.full((4, 5), 2.0, np.float32)
        assert disparity_errors(estimate, truth, filled=fill_background(estimate)) == disparity_errors(estimate, truth)
        with pytest.raises(ValueError, match="another map's"):
            disparity_errors(estimate, truth, filled=np.ones((5, 4), np.float32))

    def test_nothing_known(self):
        from stages.metrics._truth import disparity_errors

        errors = disparity_errors(np.ones((2, 2), np.float32), np.full((2, 2), np.nan, np.float32))
        assert errors == {
            "pixels": 0,
            "density": None,
            **dict.fromkeys(["epe_px", "bad1", "bad2", "bad3", "d1"]),
            **dict.fromkeys(["valid_epe_px", "valid_bad1", "valid_bad2", "valid_bad3", "valid_d1"]),
        }


class TestBox:
    def test_one_convention_for_every_box(self):
        from stages.depth.conversion import branch_crops
        from stages.types import Box

        masks = np.zeros((2, 8, 12), bool)
        masks[0, 2:5, 3:10] = True
        found = MaskSet(masks, np.ones(2, np.float32), np.array([1, 2], np.int32))
        assert found.box(0) == Box(2, 3, 5, 10) and found.box(1) is None
        crops = branch_crops(np.ones((8, 12), np.float32), found)
        assert crops.box(0) == found.box(0) and crops.box(0).shape == crops.masks[0].shape
        assert (masks[0][found.box(0).slices]).all()
        with pytest.raises(IndexError):
            masks[0][found.box(0)]  # never taken for fancy indexing


class TestTrueInstance:
    def truth(self):
        from stages.types import GroundTruth

        instances = np.zeros((2, 10, 10), bool)
        instances[0, :, :5] = instances[1, :, 5:] = True
        depth = np.full((10, 10), 1000.0, np.float32)
        return GroundTruth(depth, depth, instances, [{"id": 1}, {"id": 2}])

    def test_matched_by_overlap_share(self):
        from stages.metrics._truth import true_instance
        from stages.types import Box

        truth = self.truth()
        mask = np.zeros((10, 10), bool)
        mask[:, 3:10] = True  # 20 px on instance 0, 50 on instance 1
        assert true_instance(truth, 7, mask, Box(0, 0, 10, 10), min_share=0.25) == 1
        assert true_instance(truth, 7, mask, Box(0, 0, 10, 10), min_share=0.8) == -1
        assert true_instance(truth, 7, np.zeros((0, 0), bool), Box(0, 0, 0, 0), min_share=0.25) == -1

    def test_judged_on_the_segmenters_mask(self):
        from stages.metrics._truth import true_instance
        from stages.types import Box

        truth = self.truth()
        segment = np.zeros((1, 10, 10), bool)
        segment[0, :, 4:] = True  # mostly instance 1
        refined = np.ones((1, 1), bool)  # what is left of it after refinement: one pixel on instance 0
        segments = MaskSet(segment, np.ones(1, np.float32), np.array([7], np.int32))
        assert true_instance(truth, 7, refined, Box(0, 4, 1, 5), min_share=0.25) == 0
        assert true_instance(truth, 7, refined, Box(0, 4, 1, 5), segments=segments, min_share=0.25) == 1


class TestExportFiles:
    def test_ply_reads_back_in_open3d(self, tmp_path):
        import open3d as o3d

        from stages.io._ply import write_ply

        rng = np.random.default_rng(2)
        points, colours = rng.random((50, 3)) * 1000, rng.integers(0, 256, (50, 3)).astype(np.uint8)
        cloud = o3d.io.read_point_cloud(str(write_ply(tmp_path / "c.ply", points, colours)))
        np.testing.assert_allclose(np.asarray(cloud.points), points)
        np.testing.assert_allclose(np.asarray(cloud.colors) * 255, colours, atol=1e-6)
        assert b"element vertex 0\n" in write_ply(tmp_path / "e.ply", np.zeros((0, 3)), np.zeros((0, 3))).read_bytes()

    def test_npz_reads_back_in_numpy(self, tmp_path):
        from stages._files import write_npz

        arrays = {"ids": np.arange(3, dtype=np.int32), "depth": np.full((3, 4, 5), np.nan, np.float32), "mask": np.ones((3, 4, 5), bool)}
        with np.load(write_npz(tmp_path / "b.npz", arrays)) as back:
            assert sorted(back.files) == ["depth", "ids", "mask"]
            for name, array in arrays.items():
                np.testing.assert_array_equal(back[name], array)
                assert back[name].dtype == array.dtype
