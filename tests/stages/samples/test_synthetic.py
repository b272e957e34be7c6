"""Tests for the synthetic forestry stereo scene (stages.samples)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from stages.samples._layout import SEMANTIC_CLASSES
from stages.samples._scene import ForestScene, render_forest_scene

SKY, BRANCH, FOLIAGE, FAR_TREE = (SEMANTIC_CLASSES[k] for k in ("sky", "branch", "foliage", "far_tree"))
ARRAYS = (
    "left",
    "right",
    "depth_mm",
    "disparity",
    "depth_right_mm",
    "semantic",
    "branch_ids",
    "instance_masks",
    "sam_masks",
    "sam_scores",
    "sam_ids",
)


# The renderer's tests run on the classic layout, whose branches are wide enough at quarter scale to have an
# inside; the pruner layout's own properties are TestPrunerLayout's.
CLASSIC = "classic"


@pytest.fixture(scope="module")
def clean() -> ForestScene:
    """Quarter-scale render without sensor noise."""
    return render_forest_scene(scale=0.25, noise_sigma=0.0, layout=CLASSIC)


@pytest.fixture(scope="module")
def noisy() -> ForestScene:
    """The same scene with the default sensor noise."""
    return render_forest_scene(scale=0.25, layout=CLASSIC)


@pytest.fixture(scope="module")
def full_scale() -> ForestScene:
    """Full-scale intrinsics, one ray per pixel (enough for widths)."""
    return render_forest_scene(scale=1.0, supersample=1, noise_sigma=0.0, layout=CLASSIC)


def _inner_branch_pixels(scene: ForestScene, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Rows and columns of branch k's pixels away from its silhouette."""
    inner = cv2.erode(scene.instance_masks[k].astype(np.uint8), np.ones((3, 3), np.uint8))
    return np.nonzero(inner.astype(bool) & (scene.branch_ids == k))


def _backproject(scene: ForestScene, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    c = scene.calibration
    z = scene.depth_mm[rows, cols].astype(np.float64)
    return np.stack([(cols - c["cx"]) * z / c["fx"], (rows - c["cy"]) * z / c["fy"], z], axis=1)


def _tube_sdf(points: np.ndarray, axis: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """Signed distance to the union of the tapered axis segments (0 on the surface)."""
    best = np.full(len(points), np.inf)
    for a, b, ra, rb in zip(axis[:-1], axis[1:], radii[:-1], radii[1:]):
        ab = b - a
        t = np.clip((points - a) @ ab / (ab @ ab), 0.0, 1.0)
        dist = np.linalg.norm(points - (a + t[:, None] * ab), axis=1)
        best = np.minimum(best, dist - (ra + t * (rb - ra)))
    return best


def _near(mask: np.ndarray, other: np.ndarray) -> np.ndarray:
    """Pixels of ``mask`` within 3 px of ``other``."""
    ring = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (7, 7))
    return mask & cv2.dilate(other.astype(np.uint8), ring).astype(bool)


def _sample_right(image: np.ndarray, rows: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Linear interpolation of a right-view array along rows at columns ``x``."""
    x0 = np.floor(x).astype(int)
    f = x - x0
    if image.ndim == 3:
        f = f[:, None]
    return (1 - f) * image[rows, x0] + f * image[rows, x0 + 1]


def _width_px(mask: np.ndarray) -> float:
    """Diameter of the largest inscribed disc (the frame edge counts as background)."""
    padded = np.pad(mask, 1).astype(np.uint8)
    return 2.0 * float(cv2.distanceTransform(padded, cv2.DIST_L2, cv2.DIST_MASK_PRECISE).max())


class TestRenderForestScene:
    @pytest.mark.slow
    def test_shapes_dtypes_and_calibration(self, clean: ForestScene) -> None:
        h, w = 270, 480
        k = len(clean.branches)
        assert clean.left.shape == clean.right.shape == (h, w, 3)
        assert clean.left.dtype == clean.right.dtype == np.uint8
        for name in ("depth_mm", "disparity", "depth_right_mm"):
            assert getattr(clean, name).shape == (h, w)
            assert getattr(clean, name).dtype == np.float32
        assert clean.semantic.shape == clean.branch_ids.shape == (h, w)
        assert clean.instance_masks.shape == (k, h, w) and clean.instance_masks.dtype == bool
        m = len(clean.sam_scores)
        assert clean.sam_masks.shape == (m, h, w) and clean.sam_masks.dtype == bool
        assert clean.sam_scores.dtype == np.float32 and clean.sam_ids.shape == (m,)
        assert clean.calibration == {
            "fx": 280.0,
            "fy": 280.0,
            "cx": 240.0,
            "cy": 135.0,
            "baseline_mm": 63.0,
            "doffs": 0.0,
            "width": w,
            "height": h,
        }
        assert [b["id"] for b in clean.branches] == list(range(k))
        assert sum(b["thin"] for b in clean.branches) == 2 and k == 7

    @pytest.mark.parametrize("scale", [0.1, 0.2])
    def test_calibration_and_geometry_follow_scale(self, clean: ForestScene, scale: float) -> None:
        scene = render_forest_scene(scale=scale, supersample=1, layout=CLASSIC)
        c = scene.calibration
        assert (c["width"], c["height"]) == (round(1920 * scale), round(1080 * scale))
        assert scene.left.shape == (c["height"], c["width"], 3)
        assert c["fx"] == c["fy"] == pytest.approx(1120 * scale)
        assert (c["cx"], c["cy"]) == (pytest.approx(960 * scale), pytest.approx(540 * scale))
        assert c["baseline_mm"] == 63.0 and c["doffs"] == 0.0
        # The 3-D scene is the same at every scale; image widths scale.
        for b, ref in zip(scene.branches, clean.branches):
            np.testing.assert_array_equal(b["axis_points_mm"], ref["axis_points_mm"])
            assert b["width_px"] == pytest.approx(ref["width_px"] * scale / 0.25)

    @pytest.mark.slow
    def test_deterministic_for_a_seed(self) -> None:
        first = render_forest_scene(seed=3, scale=0.15)
        second = render_forest_scene(seed=3, scale=0.15)
        other = render_forest_scene(seed=4, scale=0.15)
        for name in ARRAYS:
            np.testing.assert_array_equal(getattr(first, name), getattr(second, name), err_msg=name)
        for b, c in zip(first.branches, second.branches):
            np.testing.assert_array_equal(b["axis_points_mm"], c["axis_points_mm"])
        assert not np.array_equal(first.left, other.left)
        assert not np.array_equal(first.depth_mm, other.depth_mm, equal_nan=True)

    def test_sky_is_nan_and_disparity_is_fb_over_z(self, clean: ForestScene) -> None:
        sky = clean.semantic == SKY
        assert 0.3 < sky.mean() < 0.9
        np.testing.assert_array_equal(np.isnan(clean.depth_mm), sky)
        np.testing.assert_array_equal(np.isnan(clean.disparity), sky)
        c = clean.calibration
        np.testing.assert_allclose(clean.disparity[~sky], c["fx"] * c["baseline_mm"] / clean.depth_mm[~sky], rtol=1e-6)
        depth = clean.depth_mm[clean.semantic == BRANCH]
        assert 900 < depth.min() and depth.max() < 2100
        far = clean.depth_mm[clean.semantic == FAR_TREE]
        assert len(far) and 3000 < far.min() and far.max() < 11000

    def test_branch_depth_lies_on_the_described_surface(self, clean: ForestScene) -> None:
        # Back-projected ground truth lands on the tube given in `branches`
        # (axis polyline and radii): to float32 precision almost everywhere,
        # within 0.1 mm where neighbouring cone segments overlap at a joint.
        for k, branch in enumerate(clean.branches):
            rows, cols = _inner_branch_pixels(clean, k)
            assert len(rows) > 20
            points = _backproject(clean, rows, cols)
            sdf = np.abs(_tube_sdf(points, branch["axis_points_mm"], branch["radii_mm"]))
            assert sdf.max() < 0.1 and np.percentile(sdf, 95) < 0.01, (k, sdf.max())

    def test_reprojection_into_right_view(self, clean: ForestScene) -> None:
        # A left branch point re-projects to x - d in the right view and has
        # the same depth there, unless something occludes it.
        c = clean.calibration
        for k in range(len(clean.branches)):
            rows, cols = _inner_branch_pixels(clean, k)
            points = _backproject(clean, rows, cols)
            x_right = c["fx"] * (points[:, 0] - c["baseline_mm"]) / points[:, 2] + c["cx"]
            np.testing.assert_allclose(x_right, cols - clean.disparity[rows, cols], atol=1e-3)
            inside = (x_right >= 0) & (x_right < clean.right.shape[1] - 1)
            seen = _sample_right(clean.depth_right_mm, rows[inside], x_right[inside])
            same = np.abs(seen - points[inside, 2]) < 0.5
            assert same.mean() > 0.9, (k, same.mean())

    def test_colour_matches_across_views(self, clean: ForestScene) -> None:
        # Bark texture is fixed to the surface: without noise, left(x) matches
        # right(x - d) at visible interior points, and a wrong disparity does not.
        left, right = clean.left.astype(np.float64), clean.right.astype(np.float64)
        errors, wrong = [], []
        for k in range(len(clean.branches)):
            rows, cols = _inner_branch_pixels(clean, k)
            x_right = cols - clean.disparity[rows, cols].astype(np.float64)
            inside = (x_right >= 2) & (x_right < right.shape[1] - 4)
            rows, cols, x_right = rows[inside], cols[inside], x_right[inside]
            seen = _sample_right(clean.depth_right_mm, rows, x_right)
            visible = np.abs(seen - clean.depth_mm[rows, cols]) < 0.5
            rows, cols, x_right = rows[visible], cols[visible], x_right[visible]
            errors.append(np.abs(left[rows, cols] - _sample_right(right, rows, x_right)))
            wrong.append(np.abs(left[rows, cols] - _sample_right(right, rows, x_right + 2)))
        errors, wrong = np.concatenate(errors), np.concatenate(wrong)
        assert np.median(errors) < 2.5 and np.percentile(errors, 90) < 8.0
        assert np.median(wrong) > 2 * np.median(errors)

    @pytest.mark.slow
    def test_sensor_noise_is_gaussian_and_independent_per_view(self, clean: ForestScene, noisy: ForestScene) -> None:
        for name in ("depth_mm", "instance_masks", "sam_masks"):
            np.testing.assert_array_equal(getattr(clean, name), getattr(noisy, name))
        inner = (clean.left > 8) & (clean.left < 247)
        diff_left = (noisy.left.astype(float) - clean.left)[inner]
        diff_right = (noisy.right.astype(float) - clean.right)[inner]
        assert abs(diff_left.mean()) < 0.05
        assert diff_left.std() == pytest.approx(np.sqrt(2.0**2 + 1 / 12), rel=0.1)
        assert abs(np.corrcoef(diff_left, diff_right)[0, 1]) < 0.05

    def test_instance_masks_are_visible_disjoint_and_cross(self, clean: ForestScene) -> None:
        masks = clean.instance_masks
        assert masks.sum(axis=0).max() == 1
        assert all(m.sum() > 50 for m in masks)
        # Where a mask's centre ray hits a branch it is that mask's branch.
        for k, m in enumerate(masks):
            hits = clean.branch_ids[m]
            assert np.mean(hits == k) > 0.95
        # Some branches cross: adjoining masks with a depth step between them.
        steps = []
        for j in range(len(masks)):
            for k in range(j + 1, len(masks)):
                side_j, side_k = _near(masks[j], masks[k]), _near(masks[k], masks[j])
                if side_j.sum() > 5 and side_k.sum() > 5:
                    depth_j = np.nanmedian(clean.depth_mm[side_j])
                    steps.append(abs(depth_j - np.nanmedian(clean.depth_mm[side_k])))
        assert len(steps) >= 3 and sorted(steps)[-2] > 100.0

    @pytest.mark.slow
    def test_thin_branches_fall_below_erosion_diameter(self, full_scale: ForestScene) -> None:
        # At the paper's intrinsics, V2's r_e = 15 px erosion deletes the thin
        # branches (narrower than 2 r_e) and keeps the thick ones.
        eroder = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (31, 31))
        for branch, mask in zip(full_scale.branches, full_scale.instance_masks):
            width = _width_px(mask)
            eroded = cv2.erode(mask.astype(np.uint8), eroder, borderValue=0).sum()
            if branch["thin"]:
                assert width < 30.0 and branch["width_px_max"] < 30.0
                assert eroded == 0
            else:
                assert width > 40.0 and 40.0 < branch["width_px"] < 120.0
                assert eroded > 0
            assert width == pytest.approx(branch["width_px_max"], rel=0.2)

    def test_sam_masks_carry_the_defects(self, clean: ForestScene) -> None:
        scores, ids, masks = clean.sam_scores, clean.sam_ids, clean.sam_masks
        kept = scores > 0.7
        assert 1 <= (~kept).sum() <= 2
        assert np.all((scores[kept] >= 0.75) & (scores[kept] <= 0.98))
        assert -1 in ids[~kept]
        # One accepted mask per branch, each a superset of the truth with
        # extra pixels (boundary contamination).
        assert sorted(ids[kept]) == list(range(len(clean.branches)))
        extras = []
        for mask, k in zip(masks[kept], ids[kept]):
            truth = clean.instance_masks[k]
            assert np.all(mask[truth])
            extras.append(mask & ~truth)
            assert extras[-1].sum() > 0
        extra = np.any(extras, axis=0)
        assert np.any(extra & (clean.semantic == SKY))
        assert np.any(extra & (clean.semantic == FOLIAGE))
        # Crossing branches claim each other's pixels.
        assert (masks[kept].sum(axis=0) > 1).sum() > 10
        assert np.any(extra & np.any(clean.instance_masks, axis=0))

    @pytest.mark.parametrize(
        ("options", "name"),
        [
            ({"seed": -1}, "seed"),
            ({"seed": 1.5}, "seed"),
            ({"scale": 0.0}, "scale"),
            ({"scale": 2.5}, "scale"),
            ({"scale": float("nan")}, "scale"),
            ({"scale": 0.001}, "scale"),
            ({"n_thick": -1}, "n_thick"),
            ({"n_thin": True}, "n_thin"),
            ({"n_thick": 0, "n_thin": 0}, "n_thick"),
            ({"noise_sigma": -1.0}, "noise_sigma"),
            ({"supersample": 2}, "supersample"),
            ({"supersample": 0}, "supersample"),
            ({"n_foliage": -2}, "n_foliage"),
            ({"n_far_trees": 0.5}, "n_far_trees"),
        ],
    )
    def test_bad_parameter_raises_naming_it(self, options: dict, name: str) -> None:
        with pytest.raises(ValueError, match=name):
            render_forest_scene(**options)

    def test_scene_content_options(self) -> None:
        bare = render_forest_scene(scale=0.1, supersample=1, n_thick=0, n_thin=2, n_foliage=0, n_far_trees=0, layout=CLASSIC)
        assert [b["thin"] for b in bare.branches] == [True, True]
        assert not np.any(bare.semantic == FOLIAGE) and not np.any(bare.semantic == FAR_TREE)
        assert -1 not in bare.sam_ids and (bare.sam_scores < 0.7).sum() == 1


def _value_noise_reference(coords: list[np.ndarray], seed: np.ndarray, period: np.ndarray | None = None) -> np.ndarray:
    """Lattice value noise in plain numpy: the definition the compiled kernel must reproduce bit for bit."""
    import itertools

    from stages.samples._textures import _HASH_MULTIPLIERS

    cells, weights = [], []
    for i, x in enumerate(coords):
        floor = np.floor(x)
        f = (x - floor).astype(np.float32)
        w = f * f * (3.0 - 2.0 * f)
        lo = floor.astype(np.int32)
        hi = lo + 1
        if period is not None and i == len(coords) - 1:
            lo = np.where(lo >= period, lo - period, lo)
            hi = np.where(hi >= period, hi - period, hi)
        mult = np.uint32(_HASH_MULTIPLIERS[i])
        cells.append((lo.view(np.uint32) * mult, hi.view(np.uint32) * mult))
        weights.append((1.0 - w, w))
    out = np.zeros(np.broadcast_shapes(*(np.shape(x) for x in coords), np.shape(seed)), np.float32)
    for corner in itertools.product((0, 1), repeat=len(coords)):
        h = seed
        weight = None
        for i, bit in enumerate(corner):
            h = h ^ cells[i][bit]
            weight = weights[i][bit] if weight is None else weight * weights[i][bit]
        h = (h ^ (h >> np.uint32(16))) * np.uint32(0x7FEB352D)
        h = (h ^ (h >> np.uint32(15))) * np.uint32(0x846CA68B)
        h ^= h >> np.uint32(16)
        out += weight * (h >> np.uint32(8)).astype(np.float32)
    return out * np.float32(2.0**-24)


@pytest.mark.parametrize("dims", [2, 3])
def test_value_noise_kernel_equals_numpy_definition(dims: int) -> None:
    from stages.samples._textures import _value_noise

    rng = np.random.default_rng(dims)
    # float32 and float64 axes, negative coordinates, and (2-D) a wrapped last axis as bark uses
    coords = [(rng.normal(size=(40, 50)) * 30).astype(np.float32 if i % 2 else np.float64) for i in range(dims)]
    seed = rng.integers(0, 2**32, size=(40, 50), dtype=np.uint32)
    period = None
    if dims == 2:
        period = rng.integers(3, 12, size=(40, 50)).astype(np.int32)
        coords[-1] = rng.random((40, 50)) * period
    np.testing.assert_array_equal(_value_noise(coords, seed, period), _value_noise_reference(coords, seed, period))


class TestConditions:
    def test_distance_factor_moves_the_camera_back_so_branches_look_smaller(self, clean):
        from stages.samples._scene import camera_shift_mm, forest_layout

        far = render_forest_scene(scale=0.25, noise_sigma=0.0, distance_factor=2.0, layout=CLASSIC)
        shift = camera_shift_mm(forest_layout(0, layout=CLASSIC), 2.0)
        # the same branches, seen from a camera moved back along its axis: a branch's true depth doubles on
        # its median, its radius does not change, and it is about half as wide in the picture
        depths = [np.median(b["axis_points_mm"][:, 2]) for b in clean.branches]
        assert shift == pytest.approx(np.median(np.concatenate([b["axis_points_mm"][:, 2] for b in clean.branches])))
        for near, far_branch, z in zip(clean.branches, far.branches, depths):
            np.testing.assert_allclose(far_branch["axis_points_mm"], near["axis_points_mm"] + [0.0, 0.0, shift], atol=1e-9)
            assert far_branch["radius_mm"] == pytest.approx(near["radius_mm"])
            assert far_branch["width_px"] == pytest.approx(near["width_px"] * z / (z + shift), rel=0.1)
        # more of the surroundings are in view: the branches cover fewer pixels, the sky more
        assert far.instance_masks.sum() < 0.4 * clean.instance_masks.sum()
        assert np.isnan(far.depth_mm).mean() > np.isnan(clean.depth_mm).mean()
        fx, baseline = far.calibration["fx"], far.calibration["baseline_mm"]
        np.testing.assert_allclose(far.disparity, fx * baseline / far.depth_mm, rtol=1e-6)

    @pytest.mark.slow
    @pytest.mark.parametrize("lighting", ["overcast", "low_sun", "backlit"])
    def test_lighting_changes_the_pictures_not_the_truth(self, clean, lighting):
        lit = render_forest_scene(scale=0.25, noise_sigma=0.0, lighting=lighting, layout=CLASSIC)
        assert np.abs(lit.left.astype(int) - clean.left.astype(int)).mean() > 3
        for name in ("depth_mm", "disparity", "instance_masks", "sam_masks"):
            np.testing.assert_array_equal(getattr(lit, name), getattr(clean, name))

    def test_low_sun_is_harder_light_than_overcast_and_backlit_branches_are_dark(self):
        def branches(lighting: str) -> tuple[float, float]:
            """Mean contrast across a branch (90th over 10th percentile of its brightness) and mean brightness."""
            scene = render_forest_scene(scale=0.25, noise_sigma=0.0, lighting=lighting, supersample=1, layout=CLASSIC)
            grey = scene.left.mean(axis=2)
            kept = [grey[m] for m in scene.instance_masks if m.sum() > 50]
            return float(np.mean([np.percentile(g, 90) / max(np.percentile(g, 10), 1) for g in kept])), float(
                np.mean([g.mean() for g in kept])
            )

        (low_contrast, low_level), (soft_contrast, soft_level) = branches("low_sun"), branches("overcast")
        back_contrast, back_level = branches("backlit")
        assert low_contrast > 1.5 * soft_contrast and soft_level > 2 * low_level
        assert back_level < 0.6 * soft_level and back_contrast < low_contrast  # in shade: dark and flat

    def test_bad_conditions_are_refused(self):
        with pytest.raises(ValueError, match="lighting must be one of sun, overcast, low_sun, backlit"):
            render_forest_scene(scale=0.1, lighting="night")
        with pytest.raises(ValueError, match="distance_factor"):
            render_forest_scene(scale=0.1, distance_factor=0.1)
        # moved in so far that the camera would sit in the branches: refused with the least factor the layout takes
        with pytest.raises(ValueError, match=r"brings the camera within \d+ mm .* takes distance_factor >= 0\.54"):
            render_forest_scene(scale=0.1, distance_factor=0.5, layout=CLASSIC)
        with pytest.raises(ValueError, match="layout must be one of pruner, classic"):
            render_forest_scene(scale=0.1, layout="orchard")

    @pytest.mark.slow
    def test_the_search_range_follows_a_camera_moved_in(self):
        from stages.io.sources import SyntheticSceneConfig, synthetic_scene
        from stages.samples._scene import camera_shift_mm, forest_layout, nearest_depth_mm

        pair = synthetic_scene(SyntheticSceneConfig(scale=0.1, supersample=1, distance_factor=0.8))["pair"]
        layout = forest_layout(0)
        nearest = nearest_depth_mm(layout) + camera_shift_mm(layout, 0.8)
        assert pair.max_disparity == pytest.approx(pair.calibration.fx * 63.0 / (800.0 * nearest / nearest_depth_mm(layout)))
        # the nearest true depth is within the range searched
        truth = synthetic_scene(SyntheticSceneConfig(scale=0.1, supersample=1, distance_factor=0.8))["truth"]
        assert np.nanmax(truth.disparity) < pair.max_disparity


@pytest.fixture(scope="module")
def pruner() -> ForestScene:
    """The default layout at quarter scale, without sensor noise."""
    return render_forest_scene(scale=0.25, noise_sigma=0.0)


class TestPrunerLayout:
    """The default layout: a pruner's branches, shadows, and a segmenter that errs both ways."""

    def test_branches_are_of_the_pruning_range_and_thin_is_what_erosion_deletes(self):
        from stages.samples._camera import _camera
        from stages.samples._layout import _image_widths
        from stages.samples._scene import forest_layout

        diameters, twigs = [], []
        for seed in range(6):
            layout = forest_layout(seed)
            for pts, radii, thin in layout.tubes:
                widths, _ = _image_widths(pts, radii, _camera(1.0))
                assert thin == (widths.max() < 30.0)  # V2's 2 r_e at full scale
            # the first five are the branches from the trunk (n_thick), the rest the twigs on them (n_thin)
            diameters += [2 * radii.mean() for _, radii, _ in layout.tubes[:5]]
            twigs += [2 * radii.mean() for _, radii, _ in layout.tubes[5:]]
        diameters, twigs = np.array(diameters), np.array(twigs)
        assert diameters.min() >= 19.0 and diameters.max() <= 91.0
        assert 0.6 < np.mean(diameters <= 50.0) < 1.0  # mostly the pruning range, a few thicker
        assert twigs.min() >= 9.9 and twigs.max() <= 18.1

    @pytest.mark.slow
    def test_other_stems_stand_behind_the_branches(self, pruner):
        stems = pruner.depth_mm[pruner.semantic == FAR_TREE]
        assert np.nanmin(stems) < 4600 and (pruner.semantic == FAR_TREE).mean() > 0.05
        assert (pruner.semantic == SKY).mean() < (render_forest_scene(scale=0.25, layout=CLASSIC).semantic == SKY).mean()

    def test_cast_shadows_darken_only_what_a_surface_hides_from_the_sun(self):
        from stages.samples._camera import _camera
        from stages.samples._raycast import LIGHTING, _render_view, _shadow_map
        from stages.samples._scene import _shadow_bounds, forest_layout
        from stages.samples._textures import _sky

        layout, cam = forest_layout(0), _camera(0.2)
        sky = _sky(cam, "blue")
        shadow = _shadow_map(layout.geometry, LIGHTING["sun"], _shadow_bounds(layout.geometry, layout.semantic))
        lit = _render_view(layout.geometry, cam, 0.0, 1, sky, 0, LIGHTING["sun"])
        cast = _render_view(layout.geometry, cam, 0.0, 1, sky, 0, LIGHTING["sun"], shadow)
        assert cast.shadow is not None and 0.005 < cast.shadow.mean() < 0.5
        darker = cast.colour.sum(axis=2) < lit.colour.sum(axis=2) - 1e-3
        np.testing.assert_array_equal(darker, cast.shadow)  # dimmer exactly where the sun is hidden
        np.testing.assert_array_equal(cast.depth, lit.depth)

    @pytest.mark.slow
    def test_a_sphere_shadows_the_ground_under_it(self):
        from stages.samples._layout import _SceneBuilder
        from stages.samples._raycast import Lighting, _shadow_map

        b = _SceneBuilder()
        ground, ball = b.new_object(0), b.new_object(1)
        b.add_ellipsoids(
            ground,
            np.array([[0.0, 500.0, 2000.0]]),
            np.eye(3)[None],
            np.array([[1000.0, 10.0, 1000.0]]),
            rgb=(1, 1, 1),
            seed=1,
            tex=(1, 1, 0),
        )
        b.add_ellipsoids(
            ball, np.array([[0.0, 300.0, 2000.0]]), np.eye(3)[None], np.array([[50.0, 50.0, 50.0]]), rgb=(1, 1, 1), seed=2, tex=(1, 1, 0)
        )
        # a tube far beside them (a scene has cones)
        b.add_tube(
            b.new_object(2),
            np.array([[5000.0, 0.0, 2000.0], [5000.0, 100.0, 2000.0]]),
            np.array([5.0, 5.0]),
            rgb=(1, 1, 1),
            seed=3,
            tex=(1, 1, 0),
        )
        g = b.build()
        up = Lighting(np.array([0.0, -1.0, 0.0], np.float32), 0.3, 0.7)  # Y points down: the sun straight above
        shadow = _shadow_map(g, up, np.array([[-1000.0, 280.0, 1000.0], [1000.0, 510.0, 3000.0]]))
        # three points on the ground's top (y = 490): under the ball's centre, 30 mm beside it, 500 mm away
        points = [np.array([0.0, 30.0, 500.0], np.float32), np.full(3, 490.0, np.float32), np.full(3, 2000.0, np.float32)]
        lit = shadow.lit(points, np.ones(3, np.float32))
        assert lit.tolist() == [0.0, 0.0, 1.0]  # under the ball (and 30 mm beside its centre) dark, 500 mm away lit

    @pytest.mark.slow
    def test_the_segmenter_errs_both_ways_each_error_mapped_to_its_truth(self, pruner):
        from stages.samples._scene import render_forest_scene as render

        errors, ids, masks, scores = pruner.sam_errors, pruner.sam_ids, pruner.sam_masks, pruner.sam_scores
        assert len(errors) == len(ids) == len(masks)
        seen = set("+".join(errors).split("+"))
        assert {"grown", "split", "shadow", "trunk", "duplicate"} <= seen
        for error, k, mask, score in zip(errors, ids, masks, scores):
            if error in ("shadow", "trunk"):  # confident false positives: no branch's
                assert k == -1 and score > 0.7 and not (mask & pruner.instance_masks.any(axis=0)).sum() > 0.5 * mask.sum()
            if "split" in error:  # two masks of one branch, disjoint, each missing the other's part
                halves = [m for e, j, m in zip(errors, ids, masks) if "split" in e and j == k]
                assert len(halves) == 2 and not (halves[0] & halves[1]).any()
                truth = pruner.instance_masks[k]
                assert (halves[0] & truth).sum() < truth.sum() and ((halves[0] | halves[1]) & truth).sum() > 0.95 * truth.sum()
            if "merged" in error:  # two branches in one mask, imitating the one holding more of it
                holding = (pruner.instance_masks[:, mask]).sum(axis=1)
                assert (holding > 0.5 * pruner.instance_masks.sum(axis=(1, 2))).sum() >= 2 and holding.argmax() == k
            if "tip_missing" in error:
                assert (mask & pruner.instance_masks[k]).sum() < 0.9 * pruner.instance_masks[k].sum()
        # a twig missed: no mask of it, and the truth says so
        missed = [b["id"] for b in pruner.branches if not b["segmented"]]
        assert all(k not in ids for k in missed) and all(pruner.branches[k]["thin"] for k in missed)
        # over seeds every error occurs
        kinds = set()
        for seed in range(1, 5):
            scene = render(seed=seed, scale=0.15, supersample=1)
            kinds |= set("+".join(scene.sam_errors).split("+"))
            kinds |= {"missed"} if not all(b["segmented"] for b in scene.branches) else set()
        assert {"tip_missing", "merged", "missed"} <= kinds | seen

    def test_the_classic_layout_keeps_its_masks_grown_outward_only(self, clean):
        assert set(clean.sam_errors) == {"grown", "duplicate", "foliage"}
        assert all(b["segmented"] for b in clean.branches)


@pytest.mark.slow
def test_in_a_sequence_the_segmenters_errors_follow_the_branches():
    from stages.samples._flight import ApproachPlan, flight_poses
    from stages.samples._scene import forest_layout

    _, _, poses = flight_poses(forest_layout(0), ApproachPlan(start_mm=3000.0, end_mm=2000.0, speed_mm_s=1000.0, rate_hz=2.0))
    by_frame = []
    for frame, pose in enumerate(poses[:3]):
        scene = render_forest_scene(scale=0.15, supersample=1, pose=(pose.rotation, pose.centre), frame=frame)
        errs = {}
        for error, k in zip(scene.sam_errors, scene.sam_ids):
            for kind in ("split", "merged", "tip_missing"):
                if kind in error:
                    errs.setdefault(kind, set()).add(int(k))
        errs["missed"] = {b["id"] for b in scene.branches if not b["segmented"]}
        by_frame.append(errs)
    # the same branch errs the same way in every frame (its masks move with the camera, its errors do not)
    for kind in ("merged", "tip_missing", "split", "missed"):
        assert by_frame[0].get(kind) == by_frame[1].get(kind) == by_frame[2].get(kind), (kind, by_frame)
    assert by_frame[0].get("merged") and by_frame[0].get("tip_missing")
