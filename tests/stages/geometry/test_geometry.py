"""Branch geometry: axes, diameters and distances of known cylinders, and the ground-truth errors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from stages.geometry import _geometry as geo
from stages.geometry.branches import BranchGeometryConfig, measure_branch
from stages.metrics._truth import geometry_errors
from stages.types import Box, BranchRecord, Calibration, GroundTruth

# a camera whose optical axis meets the test crops' middle
CAMERA = Calibration(fx=1000.0, fy=1000.0, cx=200.0, cy=60.0, baseline_mm=60.0)


def visible_cylinder(radius, direction, centre, length, *, noise, outliers, seed=0, count=6000):
    """Points a camera at the origin sees of a cylinder: its front half, with noise and far outliers."""
    rng = np.random.default_rng(seed)
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    away = np.asarray(centre, float) / np.linalg.norm(centre)
    e2 = away - (away @ d) * d
    e2 /= np.linalg.norm(e2)
    e1 = np.cross(d, e2)
    t = rng.uniform(-length / 2, length / 2, count)
    # the front half: the angle from -e2 (towards the camera) within +-80 degrees
    phi = rng.uniform(-math.radians(80), math.radians(80), count)
    normal = np.outer(-np.cos(phi), e2) + np.outer(np.sin(phi), e1)
    points = centre + np.outer(t, d) + radius * normal + rng.normal(0, noise, (count, 3))
    bad = rng.random(count) < outliers
    points[bad] += np.outer(rng.uniform(500, 5000, bad.sum()), away)  # depth outliers far behind (sky)
    return points, d


class TestCylinders:
    @pytest.mark.parametrize("radius, direction", [(40.0, (1, 0.2, 0.1)), (25.0, (0.3, 1, -0.2)), (60.0, (1, -0.5, 0.4))])
    def test_axis_diameter_and_distance(self, radius, direction):
        centre = np.array([100.0, -50.0, 1500.0])
        points, d = visible_cylinder(radius, direction, centre, 800, noise=0.5, outliers=0.1)
        rng = np.random.default_rng(1)
        line_centre, line_direction, near = geo.ransac_line(points, 100.0, rng)
        assert geo.axis_angle_deg(line_direction, d) < 2.0
        assert near.mean() == pytest.approx(0.9, abs=0.03)  # the outliers, and only they, are out
        fit = geo.cylinder_fit(
            points[near], line_centre, line_direction, segment_mm=80, tolerance_mm=3, max_radius_mm=300, min_segment_points=50, rng=rng
        )
        assert fit["diameter_fit_mm"] == pytest.approx(2 * radius, rel=0.03)
        assert 0 < fit["diameter_fit_uncertainty_mm"] < 0.1 * radius
        # the axis found a radius behind the surface line passes near the true axis
        axis_point = geo.axis_behind_surface(points[near], line_centre, line_direction, 2 * radius, 80.0)
        offset = (axis_point - centre) - ((axis_point - centre) @ d) * d
        assert np.linalg.norm(offset) < 0.1 * radius
        distance, error = geo.surface_distance(points[near])
        truth = np.median(np.linalg.norm(points[near], axis=1))
        assert distance == pytest.approx(truth) and np.linalg.norm(centre) - radius < distance < np.linalg.norm(centre)
        assert 0 < error < 5

    @pytest.mark.parametrize("width", [3, 4, 7, 10, 12, 25])
    def test_width_of_straight_bands_is_exact(self, width):
        mask = np.zeros((80, 300), bool)
        mask[20 : 20 + width, 10:290] = True
        result = geo.width_diameter(mask, np.full(mask.shape, 1500.0), CAMERA)
        assert result["width_px"] == pytest.approx(width, abs=1e-9)

    def test_width_of_a_band_with_a_notch_and_a_spur(self):
        mask = np.zeros((120, 400), bool)
        mask[40:81, 20:380] = True  # 41 px wide
        mask[40:50, 200:215] = False  # a notch
        mask[20:40, 100:104] = True  # a spur (a twig)
        z = np.full(mask.shape, 1500.0)
        result = geo.width_diameter(mask, z, CAMERA)
        assert result["width_px"] == pytest.approx(41, abs=1)
        assert result["diameter_width_mm"] == pytest.approx(41 * 1500 / (1000 - 20.5), rel=0.03)
        assert geo.width_diameter(np.zeros((10, 10), bool), z[:10, :10], CAMERA)["reason"]

    @staticmethod
    def band_scene(top, bottom, *, shape=(120, 400), grow=5, occluder=None):
        """A horizontal branch between rows ``top`` and ``bottom`` (continuous edges, pixels mixed by coverage)
        at 1500 mm before the sky, its segmenter mask grown ``grow`` px into the sky and the raw depth fattened
        over that growth (SGBM's way); ``occluder``: (columns, top, bottom) of a nearer band at 1000 mm in front."""
        rows = np.arange(shape[0])[:, None] + np.zeros(shape)

        def cover(a, b):
            return np.clip(np.minimum(rows + 0.5, b) - np.maximum(rows - 0.5, a), 0.0, 1.0)

        bark, sky, near = np.array([120.0, 100.0, 85.0]), np.array([150.0, 190.0, 235.0]), np.array([70.0, 60.0, 50.0])
        branch = cover(top, bottom)
        front = np.zeros(shape)
        if occluder is not None:
            cols, a, b = occluder
            front[:, cols] = cover(a, b)[:, cols]
        branch = branch * (1 - front)
        image = branch[..., None] * bark + front[..., None] * near + (1 - branch - front)[..., None] * sky
        true_mask = branch >= 0.5
        mask = np.zeros(shape, bool)
        rr = np.arange(shape[0])[:, None]
        lo, hi = math.floor(top + 0.5), math.ceil(bottom - 0.5)
        mask[(rr >= lo - grow) & (rr < hi + grow) & np.ones(shape, bool)] = True
        mask &= front < 0.5
        raw = np.where(mask, 1500.0, np.nan)
        raw[front >= 0.5] = 1000.0
        return np.rint(image).astype(np.uint8), true_mask, mask, raw

    @pytest.mark.parametrize("top, bottom", [(40.0, 81.0), (50.3, 62.8), (55.0, 61.0)])
    def test_width_from_the_image_ignores_the_masks_growth_and_fattening(self, top, bottom):
        image, _, mask, raw = self.band_scene(top, bottom)
        search = geo.EdgeSearch(reach_px=10.0, band_px=2.0, min_contrast=20.0, tolerance=0.05)
        z = np.full(mask.shape, 1500.0)
        edges = geo.width_diameter(mask, z, CAMERA, image=image, raw=raw, search=search)
        assert edges["width_px"] == pytest.approx(bottom - top, abs=0.15)
        assert edges["width_edges_from_image"] == 1.0 and edges["width_occluded_share"] == 0.0 and not edges["width_occluded"]
        # the mask's own edges measure its growth: 2 x 5 px too wide
        assert geo.width_diameter(mask, z, CAMERA)["width_px"] > bottom - top + 8

    def test_a_side_without_contrast_keeps_the_masks_edge(self):
        image, true_mask, _, raw = self.band_scene(40.0, 81.0, grow=0)
        image[:] = 120  # no edge in the image at all
        search = geo.EdgeSearch(reach_px=10.0, band_px=2.0, min_contrast=20.0, tolerance=0.05)
        z = np.full(true_mask.shape, 1500.0)
        result = geo.width_diameter(true_mask, z, CAMERA, image=image, raw=raw, search=search)
        assert result["width_edges_from_image"] == 0.0
        # the mask's edges: its 42 rows (row 81, half covered, is in it)
        assert result["width_px"] == pytest.approx(true_mask[:, 200].sum(), abs=0.05) == 42

    @pytest.mark.parametrize("hidden_cols, flagged", [(slice(0, 100), False), (slice(0, 300), True)])
    def test_a_nearer_branch_in_front_is_left_out_or_flagged(self, hidden_cols, flagged):
        # the nearer band hides the branch's lower half over some columns
        image, true_mask, _, raw = self.band_scene(40.0, 81.0, grow=0, occluder=(hidden_cols, 60.0, 110.0))
        search = geo.EdgeSearch(reach_px=10.0, band_px=2.0, min_contrast=20.0, tolerance=0.05)
        result = geo.width_diameter(true_mask, np.full(true_mask.shape, 1500.0), CAMERA, image=image, raw=raw, search=search)
        assert result["width_occluded"] is flagged
        if flagged:
            assert result["width_occluded_share"] > 0.5
            assert result["diameter_width_uncertainty_mm"] >= 0.5 * result["diameter_width_mm"]
        else:
            assert 0.1 < result["width_occluded_share"] < 0.5
            assert result["width_px"] == pytest.approx(41, abs=0.3)

    def test_a_hidden_silhouettes_lower_bound_is_said(self, caplog):
        points, _ = visible_cylinder(30, (1, 0.1, 0), np.array([0.0, 0.0, 1200.0]), 600, noise=0.5, outliers=0.0)
        hidden = {
            "diameter_width_mm": 31.0,
            "diameter_width_uncertainty_mm": 15.5,
            "width_px": 25.0,
            "width_occluded_share": 0.7,
            "width_occluded": True,
        }
        with caplog.at_level("WARNING"):
            record = measure_branch(BranchGeometryConfig(), 4, points, 1000.0, hidden)
        assert record.width_occluded and record.diameter_mm == 31.0
        assert any("branch 4" in r.getMessage() and "lower bound" in r.getMessage() and "70 %" in r.getMessage() for r in caplog.records)

    def test_too_small_a_branch_is_null_with_a_reason(self):
        points, _ = visible_cylinder(10, (1, 0, 0), np.array([0, 0, 1000.0]), 50, noise=0.5, outliers=0, count=40)
        record = measure_branch(BranchGeometryConfig(), 3, points, 1000.0)
        assert record.id == 3 and record.points == 40
        assert "fewer than min_points" in record.reason
        assert record.diameter_mm is None and record.axis_direction is None and record.distance_mm is None

    def test_measured_branch_record(self):
        centre = np.array([0.0, 0.0, 1200.0])
        points, d = visible_cylinder(30, (1, 0.1, 0), centre, 600, noise=0.5, outliers=0.05)
        record = measure_branch(BranchGeometryConfig(diameter_from="fit"), 1, points, 1000.0)
        assert record.reason is None and record.width_reason == "no segmenter mask for this branch"
        assert record.diameter_mm == record.diameter_fit_mm == pytest.approx(60, rel=0.1)
        assert geo.axis_angle_deg(np.array(record.axis_direction), d) < 2
        assert record.length_mm == pytest.approx(600 * 0.98, rel=0.05)
        assert record.axis_distance_mm == pytest.approx(1200, rel=0.02)
        for key in ("distance_uncertainty_mm", "axis_distance_uncertainty_mm", "length_uncertainty_mm", "axis_uncertainty_deg"):
            assert 0 < getattr(record, key) < 50


class TestTruthErrors:
    def test_hand_built_branch(self):
        # a branch of radius 10 mm along X at Z = 1000 mm, seen by a 200x200 camera with f = 1000 px
        calib = Calibration(fx=1000.0, fy=1000.0, cx=100.0, cy=100.0, baseline_mm=60.0)
        mask = np.zeros((200, 200), bool)
        mask[90:111, :] = True
        depth = np.where(mask, 990.0, np.nan).astype(np.float32)
        rows, cols = np.nonzero(mask)
        true_distance = float(
            np.median(
                np.linalg.norm(np.column_stack([(cols - 100) * 990 / 1000, (rows - 100) * 990 / 1000, np.full(rows.size, 990.0)]), axis=1)
            )
        )
        branch = {
            "id": 0,
            "thin": False,
            "axis_points_mm": np.array([[-150.0, 0, 1000], [0, 0, 1000], [150.0, 0, 1000]]),
            "radii_mm": np.array([12.0, 10.0, 8.0]),
            "width_px": 20.0,
        }
        truth = GroundTruth(depth, depth, mask[None], [branch], calibration=calib)
        tilt = math.radians(10)
        record = BranchRecord(
            0,
            500,
            diameter_mm=22.0,
            diameter_fit_mm=18.0,
            diameter_width_mm=22.0,
            distance_mm=true_distance + 5.0,
            axis_direction=[math.cos(tilt), math.sin(tilt), 0.0],
        )
        errors = geometry_errors(record, truth, 0, support=(depth, mask, Box(0, 0, 200, 200)))
        # visible axis: X in [-100, 100] mm (u in [0, 200) px), where the radius runs 11.33 -> 8.67, median 10
        assert errors.gt_diameter_mm == pytest.approx(20.0, abs=0.05)
        assert errors.gt_diameter_error_mm == pytest.approx(2.0, abs=0.05)
        assert errors.gt_diameter_rel_error == pytest.approx(0.1, abs=0.003)
        assert errors.gt_diameter_fit_error_mm == pytest.approx(2.0, abs=0.05)
        # the silhouette and the support are the same pixels here: both truths are the median over them
        assert errors.gt_silhouette_distance_mm == pytest.approx(true_distance)
        assert errors.gt_silhouette_distance_error_mm == pytest.approx(5.0)
        assert errors.gt_support_distance_mm == pytest.approx(true_distance)
        assert errors.gt_support_distance_error_mm == pytest.approx(5.0) and errors.gt_support_distance_offset_mm == pytest.approx(5.0)
        # the cut point is the visible axis point nearest the base (X = -100 mm), off the fitted line by its tilt
        assert errors.gt_cut_point_error_mm is None  # the record has no axis end points
        # a refined mask that kept the frame's left end only: its own truth is farther than the silhouette's
        part = np.zeros_like(mask)
        part[90:111, :40] = True
        rows, cols = np.nonzero(part)
        own = float(
            np.median(np.linalg.norm(np.column_stack([(cols - 100) * 0.99, (rows - 100) * 0.99, np.full(rows.size, 990.0)]), axis=1))
        )
        kept = BranchRecord(0, 500, distance_mm=own - 2.0, axis_endpoints_mm=[[-100.0, 5.0, 1000.0], [100.0, 5.0, 1000.0]])
        partial = geometry_errors(kept, truth, 0, support=(depth, part, Box(0, 0, 200, 200)))
        assert own > true_distance + 1
        assert partial.gt_support_distance_error_mm == pytest.approx(2.0) and partial.gt_support_distance_offset_mm == pytest.approx(-2.0)
        assert partial.gt_silhouette_distance_error_mm == pytest.approx(abs(own - 2.0 - true_distance))
        # the fitted axis runs 5 mm beside the true one: 5 mm off at the cut point (the base end, X = -100 mm)
        assert partial.gt_cut_point_error_mm == pytest.approx(5.0, abs=1e-6)
        assert errors.gt_axis_angle_deg == pytest.approx(10.0, abs=1e-6)
        # the nearest visible axis point is (0, 0, 1000): a record without an axis distance has no error for it
        assert errors.gt_axis_distance_mm == pytest.approx(1000.0, abs=0.5) and errors.gt_axis_distance_error_mm is None
        # a mask that shows the left half only (a segmenter's split): the truth is that half's diameter, whose
        # radii run 11.33 -> 10 (median 21.33 mm), not the whole visible branch's 20 mm
        left = mask[:, :100]
        half = geometry_errors(record, truth, 0, shown=(left, Box(0, 0, 200, 100)))
        assert half.gt_diameter_mm == pytest.approx(21.33, abs=0.05)
        assert geometry_errors(record, truth, 0, shown=(np.zeros((5, 5), bool), Box(0, 0, 5, 5))).gt_diameter_mm == pytest.approx(
            20.0, abs=0.05
        )
        # without branch geometry in the truth (Middlebury), every error is null
        bare = GroundTruth(depth, depth, mask[None], [{"id": 0, "thin": False}], calibration=calib)
        assert set(geometry_errors(record, bare, 0).as_json().values()) == {None}
        assert set(geometry_errors(None, truth, 0).as_json().values()) == {None}  # a branch not measured


class TestBranchRecord:
    def test_records_round_trip_and_export_as_before(self, tmp_path):
        import json

        from dagpipe.cache.memory import MemoryStore
        from dagpipe.model.hashing import digest_json
        from stages.types import BranchGeometry

        geometry = BranchGeometry(
            (
                BranchRecord(3, 40, reason="40 points, fewer than min_points = 200"),
                BranchRecord(5, 900, distance_mm=1200.5, axis_direction=[1.0, 0.0, 0.0], axis_endpoints_mm=[[0.0, 0, 1], [1.0, 0, 1]]),
            )
        )
        store = MemoryStore()
        info = store.save(digest_json("g"), {"geometry": geometry}, {})
        back = store.load(info, "geometry")
        assert (
            back.record(5).as_json() == geometry.record(5).as_json()
            and back.record(3).reason.startswith("40 points")
            and back.record(7) is None
        )
        (path,) = geometry.export(tmp_path, "branch_geometry")
        document = json.loads(path.read_text())
        assert document["type"] == "BranchGeometry" and document["fields"]["branches"]["value"] == geometry.summary()
        assert list(geometry.summary()[1])[:4] == ["id", "points", "reason", "distance_mm"]
        assert set(BranchRecord.MEASURES) < set(geometry.summary()[0])


class TestExactHelpers:
    """The fast paths of the edge profiles compute what the library calls they replace, to the bit."""

    def test_edge_profiles_are_map_coordinates_averaged_over_the_band(self):
        from scipy.ndimage import map_coordinates

        from stages.geometry._kernels import edge_profiles

        rng = np.random.default_rng(3)
        for (h, w), band in (((1, 1), 0), ((2, 7), 2), ((37, 53), 2), ((37, 53), 4), ((20, 30), 20)):
            image = rng.integers(0, 256, (h, w, 3)).astype(np.uint8)
            inside = (rng.random((h, w)) < 0.5).astype(np.float64)
            n = 60
            path = np.column_stack([rng.integers(0, h, n), rng.integers(0, w, n)])
            angle = rng.uniform(0, 2 * np.pi, n)
            normal = np.column_stack([np.sin(angle), np.cos(angle)])
            normal[:3] = [[1.0, 0.0], [0.0, -1.0], [1e30, 3e19]]  # along the grid, and far beyond int64's range
            tangent = np.column_stack([normal[:, 1], -normal[:, 0]])
            s = np.arange(0.0, 14.0, 0.5)
            along = np.arange(-band, band + 1, dtype=np.float64)
            for sign in (1.0, -1.0):
                profile, mask, outside = np.empty((n, s.size, 3)), np.empty((n, s.size)), np.empty((n, s.size), dtype=bool)
                edge_profiles(image, inside, path, normal, tangent, s, along, sign, profile, mask, outside)
                # the definition: every band point's coordinates, map_coordinates per channel, numpy's mean
                coords = (
                    path[:, None, None, :]
                    + sign * s[None, :, None, None] * normal[:, None, None, :]
                    + along[None, None, :, None] * tangent[:, None, None, :]
                )
                flat = coords.reshape(-1, 2).T
                # a far point samples as the point just beyond the edge (there, map_coordinates itself overflows)
                near = np.stack([np.where(np.abs(x) > 1e6, np.clip(x, -1, m), x) for x, m in ((flat[0], h), (flat[1], w))])
                shape = coords.shape[:3]
                for c in range(3):
                    expected = map_coordinates(image[..., c].astype(np.float64), near, order=1, mode="nearest")
                    assert np.array_equal(profile[..., c], expected.reshape(shape).mean(axis=2)), (h, w, band, c)
                expected = map_coordinates(inside, near, order=1, mode="constant").reshape(shape).mean(axis=2)
                assert np.array_equal(mask, expected), (h, w, band)
                in_frame = (flat[0] >= -0.5) & (flat[0] <= h - 0.5) & (flat[1] >= -0.5) & (flat[1] <= w - 0.5)
                assert np.array_equal(outside, ~in_frame.reshape(shape).all(axis=2))

    def test_scatter_matrices_are_einsum(self):
        from stages.geometry._kernels import scatter_matrices

        rng = np.random.default_rng(5)
        for resamples, n in ((1, 1), (3, 7), (40, 2000)):
            centred = rng.normal(0, 30, (resamples, n, 3)) * [1.0, 0.1, 0.01]
            out = np.empty((resamples, 3, 3))
            scatter_matrices(centred, out)
            assert np.array_equal(out, np.einsum("rni,rnj->rij", centred, centred))

    def test_masked_median_is_nanmedian(self):
        rng = np.random.default_rng(4)
        for trial in range(60):
            n, k = rng.integers(1, 40), rng.integers(1, 30)
            values = rng.normal(0, 80, (n, k, 3))
            if trial % 2:
                values = np.round(values)  # ties
            keep = rng.random((n, k)) < rng.uniform(0, 1)
            keep[0] = False  # a row with nothing kept
            with np.errstate(invalid="ignore"), pytest.warns(RuntimeWarning):
                expected = np.stack([np.nanmedian(np.where(keep, values[..., c], np.nan), axis=1) for c in range(3)], axis=1)
            assert np.array_equal(geo._masked_median(values, keep), expected, equal_nan=True)
