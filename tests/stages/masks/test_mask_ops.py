"""Tests for the maths of stages.masks (the paper's V2-V4 mask refinement)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy import ndimage as ndi
from skimage.color import rgb2lab
from skimage.morphology import skeletonize

from stages.masks._colour import ColorModel, color_validate, core_region, fit_color_model, mahalanobis, rgb_to_lab
from stages.masks._components import component_clean
from stages.masks._crops import _squared_distance, mask_bbox
from stages.masks._erosion import _lee_tables, erode, lee_skeleton, skeleton_erode
from stages.masks._overlap import overlap_resolve

# --------------------------------------------------------------------------
# shared fixtures and checks


def _blob(shape: tuple[int, int], seed: int, *, sigma: float = 6.0, level: float = 0.55) -> np.ndarray:
    """Irregular mask from thresholded smoothed noise."""
    rng = np.random.default_rng(seed)
    field = ndi.gaussian_filter(rng.random(shape), sigma)
    field = (field - field.min()) / np.ptp(field)
    return field > level


def _band(shape: tuple[int, int], rows: slice, cols: slice) -> np.ndarray:
    mask = np.zeros(shape, dtype=bool)
    mask[rows, cols] = True
    return mask


def _diagonal_branch() -> np.ndarray:
    """6-px-wide (perpendicular), 200-px-long diagonal band."""
    yy, xx = np.mgrid[:200, :200].astype(float)
    across = np.abs(xx - yy) / np.sqrt(2)
    along = (xx + yy) / np.sqrt(2)
    return (across <= 3) & (along >= 40) & (along <= 240)


def _curved_branch() -> np.ndarray:
    """6-px-wide arc of radius 90 spanning 130 degrees (about 200 px long)."""
    yy, xx = np.mgrid[:300, :300].astype(float)
    radius = np.hypot(yy - 150, xx - 150)
    angle = np.degrees(np.arctan2(yy - 150, xx - 150))
    return (np.abs(radius - 90) <= 3) & (angle >= 0) & (angle <= 130)


def _edt(mask: np.ndarray, frame_edge: str = "background") -> np.ndarray:
    """Reference distance transform: outside the frame as background, or (``"open"``) ignored, as scipy does."""
    if frame_edge == "open":
        return ndi.distance_transform_edt(mask)
    return ndi.distance_transform_edt(np.pad(mask, 1))[1:-1, 1:-1]


def _ellipse(radius: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1,) * 2).astype(bool)


def _components(mask: np.ndarray, connectivity: int = 8) -> int:
    return cv2.connectedComponents(mask.astype(np.uint8), connectivity=connectivity)[0] - 1


def _check_pure(func, mask: np.ndarray, *args, **kwargs):
    """Call `func`; assert it left its arrays alone and returned a subset."""
    before = [a.copy() for a in (mask, *args) if isinstance(a, np.ndarray)]
    out = func(mask, *args, **kwargs)
    after = [a for a in (mask, *args) if isinstance(a, np.ndarray)]
    for old, new in zip(before, after):
        np.testing.assert_array_equal(old, new)
    result = out[0] if isinstance(out, tuple) else out
    assert result.dtype == np.bool_ and result.shape == mask.shape
    assert not (result & ~mask).any(), "result is not a subset of the input"
    assert result is not mask
    return out


def _noisy_image(shape: tuple[int, int], colour: tuple[int, int, int], seed: int) -> np.ndarray:
    """Constant colour plus bounded uniform integer noise in [-10, 10]."""
    rng = np.random.default_rng(seed)
    noise = rng.integers(-10, 11, size=(*shape, 3))
    return np.clip(np.asarray(colour) + noise, 0, 255).astype(np.uint8)


# --------------------------------------------------------------------------


class TestMaskBbox:
    def test_tight_box(self):
        mask = np.zeros((10, 12), dtype=bool)
        mask[2, 3] = mask[5, 7] = True
        assert mask_bbox(mask) == (slice(2, 6), slice(3, 8))

    def test_pad_is_clipped_to_the_frame(self):
        mask = np.zeros((10, 12), dtype=bool)
        mask[0, 11] = mask[3, 9] = True
        assert mask_bbox(mask, pad=2) == (slice(0, 6), slice(7, 12))

    def test_box_holds_every_pixel(self):
        mask = _blob((80, 90), seed=0)
        box = mask_bbox(mask, pad=3)
        assert mask[box].sum() == mask.sum()

    def test_empty_is_none(self):
        assert mask_bbox(np.zeros((4, 4), dtype=bool)) is None

    @pytest.mark.parametrize("pad", [-1, 1.5, "2"])
    def test_bad_pad(self, pad):
        with pytest.raises(ValueError, match="pad"):
            mask_bbox(np.ones((3, 3), dtype=bool), pad=pad)

    def test_non_bool_mask(self):
        with pytest.raises(ValueError, match="mask"):
            mask_bbox(np.ones((3, 3), dtype=np.uint8))


class TestErode:
    @pytest.mark.parametrize("frame_edge, border_value", [("open", 1), ("background", 0)])
    @pytest.mark.parametrize("radius", [2, 5, 15])
    def test_matches_scipy_reference(self, radius, frame_edge, border_value):
        mask = _blob((140, 160), seed=1, level=0.4)
        mask[:, :3] = True  # touches the frame edge
        expected = ndi.binary_erosion(mask, structure=_ellipse(radius), border_value=border_value)
        assert expected.any()
        eroded, used = _check_pure(erode, mask, radius=radius, frame_edge=frame_edge)
        assert used == radius
        np.testing.assert_array_equal(eroded, expected)

    def test_fallback_radius_rescues_a_thin_band(self):
        mask = _band((100, 300), slice(40, 60), slice(20, 280))  # 20 px < 2 r_e
        assert not erode(mask, radius=15, fallback=())[0].any()
        eroded, used = erode(mask, radius=15)
        assert used == 7
        expected = ndi.binary_erosion(mask, structure=_ellipse(7), border_value=0)
        np.testing.assert_array_equal(eroded, expected)

    @pytest.mark.parametrize(
        ("width", "radius", "used"),
        [(31, 15, 15), (30, 15, 7), (15, 15, 7), (14, 15, 3), (7, 15, 3), (6, 15, 1), (9, 4, 4), (8, 4, 2), (4, 4, 1), (3, 1, 1)],
    )
    def test_default_schedule(self, width, radius, used):
        # A long band of width w survives the (2r+1)-tall ellipse iff w >= 2r + 1.
        mask = _band((80, 200), slice(10, 10 + width), slice(30, 170))
        eroded, got = erode(mask, radius=radius)
        assert got == used
        assert eroded.any()

    def test_everything_fails_returns_empty_and_last_radius(self):
        mask = _band((50, 50), slice(10, 12), slice(5, 45))
        eroded, used = _check_pure(erode, mask, radius=15)
        assert not eroded.any()
        assert used == 1

    def test_explicit_fallback_is_used_verbatim(self):
        mask = _band((60, 200), slice(10, 22), slice(20, 180))  # 12 px
        assert erode(mask, radius=15, fallback=(10, 5, 2))[1] == 5

    def test_frame_edge(self):
        mask = _band((100, 100), slice(0, 40), slice(0, 100))
        eroded, _ = erode(mask, radius=5, frame_edge="background")
        np.testing.assert_array_equal(eroded, _band((100, 100), slice(5, 35), slice(5, 95)))
        # open (the default): the band goes on beyond the top, left and right edges; only its bottom erodes
        np.testing.assert_array_equal(erode(mask, radius=5)[0], _band((100, 100), slice(0, 35), slice(0, 100)))

    @pytest.mark.parametrize(("radius", "used"), [(15, 1), (2, 1), (0, 0)])
    def test_empty_mask(self, radius, used):
        eroded, got = erode(np.zeros((20, 20), dtype=bool), radius=radius)
        assert not eroded.any() and got == used

    def test_radius_zero_is_identity(self):
        mask = _blob((50, 50), seed=2)
        np.testing.assert_array_equal(erode(mask, radius=0)[0], mask)

    @pytest.mark.parametrize(
        ("kwargs", "name"),
        [
            ({"radius": -1}, "radius"),
            ({"radius": 2.5}, "radius"),
            ({"radius": True}, "radius"),
            ({"radius": "15"}, "radius"),
            ({"fallback": (3, -2)}, "fallback"),
        ],
    )
    def test_bad_parameters(self, kwargs, name):
        with pytest.raises(ValueError, match=name):
            erode(np.ones((5, 5), dtype=bool), **kwargs)


class TestSkeletonErode:
    @staticmethod
    def _reference(mask: np.ndarray, radius: int, skeleton_radius: int, frame_edge: str) -> np.ndarray:
        skeleton = skeletonize(np.pad(mask, 1), method="lee")[1:-1, 1:-1]
        wide = ndi.binary_dilation(skeleton, structure=_ellipse(skeleton_radius))
        return ((_edt(mask, frame_edge) >= radius) | wide) & mask

    @pytest.mark.parametrize("frame_edge", ["open", "background"])
    @pytest.mark.parametrize("seed", [3, 4])
    def test_matches_reference_composition(self, seed, frame_edge):
        mask = _blob((150, 170), seed=seed, level=0.45)
        mask[-5:, 40:120] = True  # touches the frame edge
        got = _check_pure(skeleton_erode, mask, radius=15, frame_edge=frame_edge)
        np.testing.assert_array_equal(got, self._reference(mask, 15, 3, frame_edge))

    @staticmethod
    def _varied_mask(seed: int) -> np.ndarray:
        """Masks of many kinds: noise, blobs with holes, thin and crossing
        lines, bands with blobs, all touching the crop's edges."""
        rng = np.random.default_rng(seed)
        shape = tuple(int(v) for v in rng.integers(20, 140, 2))
        kind = seed % 5
        if kind == 0:
            mask = rng.random(shape) < rng.uniform(0.4, 0.9)
        elif kind == 1:
            mask = _blob(shape, seed, sigma=rng.uniform(2, 8), level=0.45)
            mask &= rng.random(shape) > 0.03  # pin holes
        elif kind == 2:
            canvas = np.zeros(shape, np.uint8)
            for _ in range(6):
                p, q = (tuple(int(v) for v in rng.integers(0, shape[::-1])) for _ in range(2))
                cv2.line(canvas, p, q, 1, thickness=int(rng.integers(1, 4)))
            mask = canvas.astype(bool)
        elif kind == 3:
            canvas = np.zeros(shape, np.uint8)
            points = rng.integers(0, shape[::-1], (5, 2)).astype(np.int32)
            cv2.polylines(canvas, [points], False, 1, thickness=int(rng.integers(8, 25)))
            cv2.circle(canvas, tuple(int(v) for v in points[2]), 12, 1, -1)
            mask = canvas.astype(bool)
        else:
            mask = ndi.binary_dilation(rng.random(shape) < 0.01, iterations=int(rng.integers(1, 6)))
        mask[0, :] |= rng.random(shape[1]) < 0.5  # frame contact
        return mask

    @pytest.mark.parametrize("seed", range(20))
    def test_skeleton_is_skimage_lee(self, seed):
        mask = self._varied_mask(seed)
        expected = skeletonize(np.pad(mask, 1), method="lee")[1:-1, 1:-1]
        got = lee_skeleton(mask)
        assert got.dtype == np.uint8 and got.shape == mask.shape
        np.testing.assert_array_equal(got.view(bool), expected)

    @pytest.mark.parametrize(
        "mask",
        [
            np.ones((1, 1), bool),
            np.ones((1, 9), bool),
            np.ones((7, 1), bool),
            np.eye(12, dtype=bool),
            np.ones((30, 40), bool),
            np.zeros((5, 5), bool),
        ],
        ids=["pixel", "row", "column", "diagonal", "rectangle", "empty"],
    )
    def test_skeleton_is_skimage_lee_on_simple_shapes(self, mask):
        expected = skeletonize(np.pad(mask, 1), method="lee")[1:-1, 1:-1]
        np.testing.assert_array_equal(lee_skeleton(mask).view(bool), expected)

    def test_point_tables(self):
        deletable, simple = _lee_tables()
        interior, isolated, end = 255, 0, 1 << 1  # end: only the pixel above
        edge = 0b11111000  # background above: a straight border pixel
        assert not deletable[interior] and simple[interior]  # removal would punch a hole
        assert not deletable[isolated] and simple[isolated]  # removal would lose a component
        assert not deletable[end] and simple[end]  # an end point is kept
        assert deletable[edge] and simple[edge]
        bridge = (1 << 1) | (1 << 6)  # above and below only: removal splits
        assert not simple[bridge] and not deletable[bridge]

    @pytest.mark.parametrize("frame_edge", ["open", "background"])
    @pytest.mark.parametrize("seed", range(5))
    @pytest.mark.parametrize("limit", [0, 1, 3, 15, 40])
    def test_clipped_distance_matches_scipy(self, seed, limit, frame_edge):
        mask = self._varied_mask(seed)[5:, 3:]  # a strided view, as crops are
        whole = (slice(0, mask.shape[0]), slice(0, mask.shape[1]))  # the crop is the whole frame
        got = _squared_distance(mask, limit, whole, mask.shape, frame_edge)
        assert got.dtype == np.int32
        expected = np.minimum(np.rint(_edt(mask, frame_edge) ** 2), limit**2) if mask.any() else 0
        if frame_edge == "open" and mask.all():
            expected = np.full(mask.shape, limit**2)  # no background anywhere: every distance is beyond the limit
        np.testing.assert_array_equal(got, expected)

    @pytest.mark.parametrize("make", [_diagonal_branch, _curved_branch])
    def test_thin_branch_stays_one_component(self, make):
        mask = make()
        assert _components(mask) == 1
        refined = _check_pure(skeleton_erode, mask, radius=15)
        assert _components(refined) == 1
        # the bridge spans the branch, not just a piece of it
        rows, cols = mask_bbox(refined)
        full_rows, full_cols = mask_bbox(mask)
        assert rows.stop - rows.start >= 0.9 * (full_rows.stop - full_rows.start)
        assert cols.stop - cols.start >= 0.9 * (full_cols.stop - full_cols.start)
        eroded, _ = erode(mask, radius=15, fallback=())
        assert not eroded.any()

    def test_thick_disk_loses_its_boundary_ring(self):
        yy, xx = np.mgrid[:120, :120]
        mask = (yy - 60) ** 2 + (xx - 60) ** 2 <= 40**2
        dist = _edt(mask)
        refined = skeleton_erode(mask, radius=15)
        skeleton = skeletonize(mask, method="lee")
        near_skeleton = ndi.distance_transform_edt(~skeleton) <= 3
        ring = mask & (dist < 15) & ~near_skeleton
        assert ring.sum() > 2500  # most of the 3 000-px ring
        assert not (refined & ring).any()
        np.testing.assert_array_equal(refined & (dist >= 15), dist >= 15)

    def test_default_skeleton_radius_rounds_down(self):
        mask = _curved_branch()
        for radius, skeleton_radius in ((15, 3), (20, 5), (8, 3)):
            np.testing.assert_array_equal(
                skeleton_erode(mask, radius=radius),
                skeleton_erode(mask, radius=radius, skeleton_radius=skeleton_radius),
            )
        assert not np.array_equal(skeleton_erode(mask, radius=15), skeleton_erode(mask, radius=15, skeleton_radius=4))

    def test_frame_edge_counts_as_background(self):
        mask = _band((60, 120), slice(0, 50), slice(10, 110))
        refined = skeleton_erode(mask, radius=15, frame_edge="background")
        # rows near the top edge are near "background" too, so they go unless
        # they are close to the skeleton (which runs along row 24 or 25)
        assert not refined[:10].any()
        assert refined[15:35, 30:90].all()

    def test_empty_mask(self):
        assert not skeleton_erode(np.zeros((30, 30), dtype=bool)).any()

    def test_radius_zero_keeps_the_mask(self):
        mask = _blob((60, 60), seed=5)
        np.testing.assert_array_equal(skeleton_erode(mask, radius=0), mask)

    @pytest.mark.parametrize(
        ("kwargs", "name"),
        [
            ({"radius": -3}, "radius"),
            ({"radius": 7.5}, "radius"),
            ({"skeleton_radius": -1}, "skeleton_radius"),
            ({"skeleton_radius": 1.2}, "skeleton_radius"),
        ],
    )
    def test_bad_parameters(self, kwargs, name):
        with pytest.raises(ValueError, match=name):
            skeleton_erode(np.ones((5, 5), dtype=bool), **kwargs)


class TestRgbToLab:
    def test_known_colours(self):
        image = np.array([[[255, 255, 255], [0, 0, 0], [255, 0, 0]]], dtype=np.uint8)
        lab = rgb_to_lab(image)
        assert lab.dtype == np.float32 and lab.shape == (1, 3, 3)
        np.testing.assert_allclose(lab[0, 0], [100, 0, 0], atol=0.05)
        np.testing.assert_allclose(lab[0, 1], [0, 0, 0], atol=0.05)
        np.testing.assert_allclose(lab[0, 2], [53.24, 80.09, 67.20], atol=0.2)

    def test_matches_skimage(self):
        image = np.random.default_rng(6).integers(0, 256, size=(32, 32, 3), dtype=np.uint8)
        np.testing.assert_allclose(rgb_to_lab(image), rgb2lab(image), atol=0.3)

    def test_input_not_modified(self):
        image = np.random.default_rng(7).integers(0, 256, size=(4, 4, 3), dtype=np.uint8)
        copy = image.copy()
        rgb_to_lab(image)
        np.testing.assert_array_equal(image, copy)

    @pytest.mark.parametrize(
        "image",
        [np.zeros((4, 4, 3), np.float32), np.zeros((4, 4), np.uint8), np.zeros((4, 4, 4), np.uint8)],
    )
    def test_bad_image(self, image):
        with pytest.raises(ValueError, match="image"):
            rgb_to_lab(image)


class TestCoreRegion:
    def test_large_mask_uses_the_full_radius(self):
        mask = _band((200, 200), slice(20, 180), slice(30, 170))
        core, used = _check_pure(core_region, mask)
        assert used == 25
        np.testing.assert_array_equal(core, mask & (_edt(mask) >= 25))

    def test_small_mask_shrinks_the_radius(self):
        # In a 30x30 square D = min distance to the outside + 1 along an axis,
        # so {D >= r} is a (32 - 2r)-sided square: r = 11 is the largest
        # radius leaving >= 100 pixels (a 10x10 core).
        mask = _band((60, 60), slice(15, 45), slice(10, 40))
        core, used = core_region(mask)
        assert used == 11
        np.testing.assert_array_equal(core, _band((60, 60), slice(25, 35), slice(20, 30)))

    def test_radius_reduction_honours_min_pixels(self):
        mask = _band((60, 60), slice(15, 45), slice(10, 40))
        core, used = core_region(mask, min_pixels=101)
        assert used == 10 and core.sum() == 12 * 12

    def test_mask_below_min_pixels_is_its_own_core(self):
        mask = _band((20, 20), slice(5, 10), slice(5, 10))
        core, used = core_region(mask)
        np.testing.assert_array_equal(core, mask)
        assert used == 1

    def test_frame_edge(self):
        mask = _band((60, 60), slice(0, 30), slice(10, 40))
        core, used = core_region(mask, frame_edge="background")
        assert used == 11
        np.testing.assert_array_equal(core, _band((60, 60), slice(10, 20), slice(20, 30)))
        # open: the top edge is no boundary, so the core reaches it and a deeper radius still keeps 100 pixels
        core, used = core_region(mask)
        assert used == 13 and core[0].sum() == 6 and core.sum() == 6 * 18
        np.testing.assert_array_equal(core, mask & (_edt(mask, "open") >= 13))

    def test_empty_mask(self):
        core, used = core_region(np.zeros((10, 10), dtype=bool))
        assert not core.any() and used == 0

    @pytest.mark.parametrize(
        ("kwargs", "name"),
        [({"core_radius": -1}, "core_radius"), ({"core_radius": 2.5}, "core_radius"), ({"min_pixels": 0}, "min_pixels")],
    )
    def test_bad_parameters(self, kwargs, name):
        with pytest.raises(ValueError, match=name):
            core_region(np.ones((5, 5), dtype=bool), **kwargs)


class TestFitColorModel:
    @pytest.mark.slow
    def test_mean_and_covariance(self):
        rng = np.random.default_rng(8)
        lab = rng.normal(size=(40, 50, 3)) * [5.0, 2.0, 1.0] + [50.0, 10.0, -5.0]
        core = rng.random((40, 50)) < 0.5
        model = fit_color_model(lab, core, eps=1e-3)
        pixels = lab[core]
        np.testing.assert_allclose(model.mean, pixels.mean(axis=0))
        np.testing.assert_allclose(model.covariance, np.cov(pixels.T) + 1e-3 * np.eye(3))
        white = model.whitening
        np.testing.assert_allclose(white @ model.covariance @ white.T, np.eye(3), atol=1e-10)

    def test_constant_core_is_regularised(self):
        lab = np.full((10, 10, 3), 30.0)
        model = fit_color_model(lab, np.ones((10, 10), dtype=bool), eps=0.5)
        np.testing.assert_allclose(model.covariance, 0.5 * np.eye(3))

    def test_single_pixel_core(self):
        lab = np.arange(300.0).reshape(10, 10, 3)
        core = np.zeros((10, 10), dtype=bool)
        core[3, 4] = True
        model = fit_color_model(lab, core)
        np.testing.assert_allclose(model.mean, lab[3, 4])
        np.testing.assert_allclose(model.covariance, 1e-3 * np.eye(3))

    def test_model_is_frozen_and_read_only(self):
        model = fit_color_model(np.ones((4, 4, 3)), np.ones((4, 4), dtype=bool))
        with pytest.raises(AttributeError):
            model.mean = np.zeros(3)
        with pytest.raises(ValueError):
            model.mean[0] = 1.0

    def test_empty_core(self):
        with pytest.raises(ValueError, match="core is empty"):
            fit_color_model(np.ones((4, 4, 3)), np.zeros((4, 4), dtype=bool))

    def test_singular_covariance_without_eps(self):
        with pytest.raises(ValueError, match="positive definite"):
            fit_color_model(np.ones((4, 4, 3)), np.ones((4, 4), dtype=bool), eps=0)

    @pytest.mark.parametrize("eps", [-1e-3, float("nan")])
    def test_bad_eps(self, eps):
        with pytest.raises(ValueError, match="eps"):
            fit_color_model(np.ones((4, 4, 3)), np.ones((4, 4), dtype=bool), eps=eps)

    def test_shape_mismatch(self):
        with pytest.raises(ValueError, match="lab"):
            fit_color_model(np.ones((4, 5, 3)), np.ones((4, 4), dtype=bool))


class TestMahalanobis:
    def test_matches_quadratic_form(self):
        rng = np.random.default_rng(9)
        a = rng.normal(size=(3, 3))
        model = ColorModel(mean=[40.0, 5.0, -3.0], covariance=a @ a.T + np.eye(3))
        lab = rng.normal(size=(6, 7, 3)) * 4 + model.mean
        diff = lab - model.mean
        precision = np.linalg.inv(model.covariance)
        expected = np.sqrt(np.einsum("...i,ij,...j->...", diff, precision, diff))
        got = mahalanobis(lab, model)
        assert got.shape == (6, 7)
        np.testing.assert_allclose(got, expected, rtol=1e-10)

    def test_unit_model_is_euclidean(self):
        model = ColorModel(mean=np.zeros(3), covariance=np.eye(3))
        np.testing.assert_allclose(mahalanobis(np.array([[3.0, 4.0, 0.0]]), model), [5.0])

    def test_bad_last_axis(self):
        model = ColorModel(mean=np.zeros(3), covariance=np.eye(3))
        with pytest.raises(ValueError, match="lab"):
            mahalanobis(np.zeros((4, 2)), model)

    def test_non_symmetric_covariance(self):
        with pytest.raises(ValueError, match="symmetric"):
            ColorModel(mean=np.zeros(3), covariance=np.triu(np.ones((3, 3))) + np.eye(3))


class TestColorValidate:
    @staticmethod
    def _scene():
        image = _noisy_image((200, 300), (140, 100, 60), seed=10)
        mask = _band((200, 300), slice(50, 150), slice(50, 250))
        foliage = _band((200, 300), slice(52, 60), slice(100, 108))  # near the edge, off the core
        image[foliage] = (60, 160, 60)
        return image, mask, foliage

    @pytest.mark.slow
    def test_removes_planted_blob_keeps_the_rest(self):
        image, mask, foliage = self._scene()
        lab = rgb_to_lab(image)
        validated, model = _check_pure(color_validate, mask, lab)
        np.testing.assert_array_equal(validated, mask & ~foliage)
        base = rgb_to_lab(np.array([[[140, 100, 60]]], np.uint8))[0, 0]
        np.testing.assert_allclose(model.mean, base, atol=0.5)

    def test_threshold_controls_rejection(self):
        image, mask, _ = self._scene()
        validated, _ = color_validate(mask, rgb_to_lab(image), tau_m=1.0)
        assert 0 < validated.sum() < 0.8 * mask.sum()

    def test_model_comes_from_the_core(self):
        image, mask, _ = self._scene()
        lab = rgb_to_lab(image)
        _, model = color_validate(mask, lab, core_radius=30)
        core, _ = core_region(mask, core_radius=30)
        np.testing.assert_allclose(model.mean, lab[core].astype(np.float64).mean(axis=0), rtol=1e-9)

    def test_small_mask_touching_the_border(self):
        image = _noisy_image((40, 40), (90, 90, 90), seed=11)
        mask = _band((40, 40), slice(0, 8), slice(0, 8))
        validated, model = _check_pure(color_validate, mask, rgb_to_lab(image))
        assert model is not None and validated.sum() > 0.9 * mask.sum()

    def test_empty_mask(self):
        validated, model = color_validate(np.zeros((10, 10), dtype=bool), np.zeros((10, 10, 3)))
        assert not validated.any() and model is None

    @pytest.mark.parametrize(
        ("kwargs", "name"),
        [
            ({"tau_m": 0}, "tau_m"),
            ({"tau_m": -1.0}, "tau_m"),
            ({"eps": -1.0}, "eps"),
            ({"core_radius": -2}, "core_radius"),
            ({"min_core_pixels": 0}, "min_core_pixels"),
        ],
    )
    def test_bad_parameters(self, kwargs, name):
        with pytest.raises(ValueError, match=name):
            color_validate(np.ones((5, 5), dtype=bool), np.zeros((5, 5, 3)), **kwargs)

    def test_lab_shape_mismatch(self):
        with pytest.raises(ValueError, match="lab"):
            color_validate(np.ones((5, 5), dtype=bool), np.zeros((5, 6, 3)))


class TestComponentClean:
    @staticmethod
    def _scene():
        mask = _band((200, 200), slice(10, 110), slice(10, 110))  # 10 000 px
        below = _band((200, 200), slice(150, 159), slice(10, 21))  # 99 px
        exact = _band((200, 200), slice(150, 160), slice(50, 60))  # 100 px
        above = _band((200, 200), slice(180, 181), slice(10, 111))  # 101 px
        return mask, below, exact, above

    def test_one_percent_rule(self):
        main, below, exact, above = self._scene()
        mask = main | below | exact | above
        clean = _check_pure(component_clean, mask)
        np.testing.assert_array_equal(clean, main | exact | above)

    def test_connectivity(self):
        main = _band((150, 150), slice(0, 100), slice(0, 100))
        corner = _band((150, 150), slice(100, 105), slice(100, 105))  # touches diagonally
        mask = main | corner
        np.testing.assert_array_equal(component_clean(mask, connectivity=8), mask)
        np.testing.assert_array_equal(component_clean(mask, connectivity=4), main)

    def test_fraction_bounds(self):
        main, below, _, _ = self._scene()
        mask = main | below
        np.testing.assert_array_equal(component_clean(mask, min_fraction=0.0), mask)
        np.testing.assert_array_equal(component_clean(mask, min_fraction=1.0), main)

    def test_empty_mask(self):
        assert not component_clean(np.zeros((10, 10), dtype=bool)).any()

    @pytest.mark.parametrize(
        ("kwargs", "name"),
        [({"min_fraction": -0.1}, "min_fraction"), ({"min_fraction": 1.5}, "min_fraction"), ({"connectivity": 6}, "connectivity")],
    )
    def test_bad_parameters(self, kwargs, name):
        with pytest.raises(ValueError, match=name):
            component_clean(np.ones((5, 5), dtype=bool), **kwargs)


class TestOverlapResolve:
    @staticmethod
    def _scene():
        shape = (60, 100)
        image = _noisy_image(shape, (170, 60, 50), seed=12)
        image[:, 50:] = _noisy_image((60, 50), (60, 150, 70), seed=13)
        lab = rgb_to_lab(image)
        red = _band(shape, slice(0, 60), slice(0, 60))
        green = _band(shape, slice(0, 60), slice(40, 100))
        models = [
            fit_color_model(lab, _band(shape, slice(0, 60), slice(0, 40))),
            fit_color_model(lab, _band(shape, slice(0, 60), slice(60, 100))),
        ]
        return np.stack([red, green]), lab, models

    @staticmethod
    def _check_invariants(masks: np.ndarray, resolved: np.ndarray) -> None:
        assert resolved.shape == masks.shape and resolved.dtype == np.bool_
        assert resolved.sum(axis=0).max() <= 1, "masks overlap"
        assert not (resolved & ~masks).any(), "not a subset"
        np.testing.assert_array_equal(resolved.any(axis=0), masks.any(axis=0))

    def test_contested_pixels_go_to_the_closer_colour(self):
        masks, lab, models = self._scene()
        copy = masks.copy()
        resolved = overlap_resolve(masks, lab, models)
        np.testing.assert_array_equal(masks, copy)
        self._check_invariants(masks, resolved)
        shape = masks.shape[1:]
        np.testing.assert_array_equal(resolved[0], _band(shape, slice(0, 60), slice(0, 50)))
        np.testing.assert_array_equal(resolved[1], _band(shape, slice(0, 60), slice(50, 100)))

    def test_ties_go_to_the_lowest_index(self):
        masks, lab, models = self._scene()
        resolved = overlap_resolve(masks, lab, [models[1], models[1]])
        np.testing.assert_array_equal(resolved[0], masks[0])
        np.testing.assert_array_equal(resolved[1], masks[1] & ~masks[0])

    def test_model_less_mask_never_wins(self):
        masks, lab, models = self._scene()
        resolved = overlap_resolve(masks, lab, [None, models[0]])
        np.testing.assert_array_equal(resolved[1], masks[1])
        np.testing.assert_array_equal(resolved[0], masks[0] & ~masks[1])

    def test_all_model_less_goes_to_the_lowest_index(self):
        masks, lab, _ = self._scene()
        resolved = overlap_resolve(masks[::-1].copy(), lab, [None, None])
        np.testing.assert_array_equal(resolved[0], masks[1])
        np.testing.assert_array_equal(resolved[1], masks[0] & ~masks[1])

    def test_three_masks_one_pixel(self):
        lab = np.zeros((20, 20, 3))
        lab[5, 5] = (10.0, 0.0, 0.0)
        masks = np.zeros((3, 20, 20), dtype=bool)
        masks[:, 5, 5] = True
        masks[0, 0:3, 0:3] = True  # bbox far from the others: uncontested
        models = [ColorModel(mean=(m, 0, 0), covariance=np.eye(3)) for m in (0.0, 11.0, 9.5)]
        resolved = overlap_resolve(masks, lab, models)
        assert resolved[:, 5, 5].tolist() == [False, False, True]
        assert resolved[0, 0:3, 0:3].all()
        self._check_invariants(masks, resolved)

    def test_overlapping_boxes_without_shared_pixels(self):
        masks = np.zeros((2, 30, 30), dtype=bool)
        masks[0, 5:25, 5] = masks[0, 5, 5:25] = True  # an L
        masks[1, 10:20, 10:20] = True  # inside the L's box, not on it
        resolved = overlap_resolve(masks, np.zeros((30, 30, 3)), [None, None])
        np.testing.assert_array_equal(resolved, masks)
        assert resolved is not masks

    def test_empty_and_single_stacks(self):
        lab = np.zeros((8, 8, 3))
        assert overlap_resolve(np.zeros((0, 8, 8), dtype=bool), lab, []).shape == (0, 8, 8)
        masks = np.zeros((2, 8, 8), dtype=bool)
        masks[1, 2:4, 2:4] = True
        np.testing.assert_array_equal(overlap_resolve(masks, lab, [None, None]), masks)

    def test_bad_arguments(self):
        masks, lab, models = self._scene()
        with pytest.raises(ValueError, match="models"):
            overlap_resolve(masks, lab, models[:1])
        with pytest.raises(ValueError, match=r"models\[1\]"):
            overlap_resolve(masks, lab, [models[0], "red"])
        with pytest.raises(ValueError, match="masks"):
            overlap_resolve(masks.astype(np.uint8), lab, models)
        with pytest.raises(ValueError, match="lab"):
            overlap_resolve(masks, lab[:, :50], models)
