"""Tests for the maths of stages.depth (the paper's V5 and V6 depth denoising)."""

from __future__ import annotations

import math

import numba
import numpy as np
import pytest
from skimage.color import rgb2lab

from stages.depth import _bilateral, _local, _statistics
from stages.depth._bilateral import adaptive_bilateral, branch_sigma_d
from stages.depth._global import iqr_outliers, mad_global, zscore_outliers
from stages.depth._guided import guidance_image, guided_filter
from stages.depth._local import local_mad, local_outliers, median_smooth, spatial_consensus

# --------------------------------------------------------------------------
# shared data and references


def _scene(seed: int = 0, shape: tuple[int, int] = (40, 60)) -> tuple[np.ndarray, np.ndarray]:
    """Noisy sloped plane with spikes, NaN holes and a ragged branch mask.

    Outside the mask the crop holds junk (NaN, inf, huge values) that no
    function may read.
    """
    rng = np.random.default_rng(seed)
    h, w = shape
    yy, xx = np.mgrid[:h, :w]
    depth = 1000 + 0.5 * xx + 0.3 * yy + rng.normal(0, 3, shape)
    spikes = rng.random(shape) < 0.03
    depth[spikes] += rng.choice([-1, 1], spikes.sum()) * rng.uniform(50, 300, spikes.sum())
    depth = depth.astype(np.float32)
    mask = np.abs(yy - h / 2 - 5 * np.sin(xx / 9)) < h / 3
    mask &= rng.random(shape) > 0.05
    depth[mask & (rng.random(shape) < 0.08)] = np.nan
    ys, xs = np.nonzero(mask)
    depth[ys[7], xs[7]] = np.inf  # non-finite in the mask: invalid, like NaN
    junk = np.array([np.nan, np.inf, -np.inf, 1e30, -5.0, 0.0], dtype=np.float32)
    depth[~mask] = rng.choice(junk, (~mask).sum())
    return depth, mask


def _guidance(shape: tuple[int, int], seed: int = 5) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.random(shape).astype(np.float32)


def _plane(shape: tuple[int, int], seed: int, noise: float) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return (1000 + rng.normal(0, noise, shape)).astype(np.float32)


def _window_values(depth: np.ndarray, mask: np.ndarray, y: int, x: int, window: int) -> np.ndarray:
    """Valid in-mask values of the window centred on (y, x), by brute force."""
    r = window // 2
    y0, x0 = max(0, y - r), max(0, x - r)
    values = depth[y0 : y + r + 1, x0 : x + r + 1]
    keep = mask[y0 : y + r + 1, x0 : x + r + 1] & np.isfinite(values)
    return values[keep]


def _bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float32).view(np.uint32)


def _with_threads(count: int, func, *args, **kwargs):
    """Call ``func`` with numba limited to ``count`` threads."""
    before = numba.get_num_threads()
    numba.set_num_threads(count)
    try:
        return func(*args, **kwargs)
    finally:
        numba.set_num_threads(before)


needs_two_threads = pytest.mark.skipif(numba.config.NUMBA_NUM_THREADS < 2, reason="numba has a single thread here")


DEPTH_FUNCTIONS = {
    "iqr_outliers": iqr_outliers,
    "zscore_outliers": zscore_outliers,
    "local_outliers": local_outliers,
    "median_smooth": median_smooth,
    "mad_global": mad_global,
    "spatial_consensus": spatial_consensus,
    "spatial_consensus_neighbours": lambda d, m: spatial_consensus(d, m, consensus="neighbours"),
    "local_mad": local_mad,
    "guided_filter": lambda d, m: guided_filter(d, m, _guidance(d.shape)),
    "adaptive_bilateral": adaptive_bilateral,
    "adaptive_bilateral_square": lambda d, m: adaptive_bilateral(d, m, footprint="square"),
}
all_functions = pytest.mark.parametrize("func", DEPTH_FUNCTIONS.values(), ids=DEPTH_FUNCTIONS.keys())


# --------------------------------------------------------------------------
# invariants every depth function must satisfy


@pytest.mark.filterwarnings("error")
class TestInvariants:
    @all_functions
    def test_new_float32_array_and_input_untouched(self, func):
        depth, mask = _scene()
        depth_before, mask_before = depth.copy(), mask.copy()
        out = func(depth, mask)
        assert out.dtype == np.float32 and out.shape == depth.shape
        assert out is not depth
        np.testing.assert_array_equal(_bits(depth), _bits(depth_before))
        np.testing.assert_array_equal(mask, mask_before)

    @all_functions
    def test_changes_something(self, func):
        depth, mask = _scene()
        out = func(depth, mask)
        valid = mask & np.isfinite(depth)
        assert not np.array_equal(out[valid], depth[valid])

    @all_functions
    def test_outside_mask_unchanged_bit_for_bit(self, func):
        depth, mask = _scene()
        out = func(depth, mask)
        np.testing.assert_array_equal(_bits(out[~mask]), _bits(depth[~mask]))

    @all_functions
    def test_non_finite_stays_and_finite_stays_finite(self, func):
        depth, mask = _scene()
        out = func(depth, mask)
        invalid = ~np.isfinite(depth)
        np.testing.assert_array_equal(_bits(out[invalid]), _bits(depth[invalid]))
        assert np.all(np.isfinite(out[~invalid]))

    @all_functions
    def test_never_reads_outside_mask(self, func):
        depth, mask = _scene()
        other = depth.copy()
        other[~mask] = np.random.default_rng(9).normal(0, 1e4, (~mask).sum())
        np.testing.assert_array_equal(_bits(func(depth, mask)[mask]), _bits(func(other, mask)[mask]))

    @all_functions
    def test_in_mask_nan_behaves_as_outside(self, func):
        depth, mask = _scene()
        finite = mask & np.isfinite(depth)
        np.testing.assert_array_equal(_bits(func(depth, mask)[finite]), _bits(func(depth, finite)[finite]))

    @all_functions
    def test_empty_mask_returns_input(self, func):
        depth, mask = _scene()
        out = func(depth, np.zeros_like(mask))
        np.testing.assert_array_equal(_bits(out), _bits(depth))

    @all_functions
    def test_mask_without_valid_depth_returns_input(self, func):
        depth, mask = _scene()
        depth[mask] = np.nan
        np.testing.assert_array_equal(_bits(func(depth, mask)), _bits(depth))

    @all_functions
    def test_constant_depth_is_degenerate_and_unchanged(self, func):
        # MAD = 0 and sigma = 0 everywhere: nothing may be divided by zero.
        _, mask = _scene()
        depth = np.full(mask.shape, 1234.5, dtype=np.float32)
        np.testing.assert_array_equal(_bits(func(depth, mask)), _bits(depth))

    @all_functions
    def test_single_valid_pixel_is_unchanged(self, func):
        depth, _ = _scene()
        mask = np.zeros(depth.shape, dtype=bool)
        mask[20, 30] = True
        depth[20, 30] = 987.25
        np.testing.assert_array_equal(_bits(func(depth, mask)), _bits(depth))

    @all_functions
    @pytest.mark.parametrize(
        ("depth", "mask", "name"),
        [
            (np.zeros((4, 4, 1), np.float32), np.ones((4, 4, 1), bool), "depth"),
            (np.zeros((4, 4), np.int32), np.ones((4, 4), bool), "depth"),
            (np.zeros((4, 4), np.float32), np.ones((4, 4), np.uint8), "mask"),
            (np.zeros((4, 4), np.float32), np.ones((4, 5), bool), "mask"),
        ],
    )
    def test_bad_arrays(self, func, depth, mask, name):
        with pytest.raises(ValueError, match=name):
            func(depth, mask)

    @pytest.mark.parametrize(
        "func",
        [mad_global, spatial_consensus, local_mad],
        ids=["mad_global", "spatial_consensus", "local_mad"],
    )
    def test_zero_mad_leaves_a_plateau_spike(self, func):
        # more than half the values equal: MAD = 0, the spike is not judged
        depth = np.full((15, 15), 1000.0, dtype=np.float32)
        depth[7, 7] = 1100.0
        np.testing.assert_array_equal(func(depth, np.ones(depth.shape, dtype=bool)), depth)


# --------------------------------------------------------------------------
# the shared local-statistics kernel


class TestLocalStats:
    @pytest.mark.parametrize("window", [1, 3, 5, 7, 11])
    def test_matches_brute_force(self, window):
        rng = np.random.default_rng(window)
        depth = rng.normal(1000, 5, (13, 17)).astype(np.float32)
        ties = rng.random(depth.shape) < 0.4
        depth[ties] = np.round(depth[ties] / 3) * 3
        depth[rng.random(depth.shape) < 0.2] = np.nan
        mask = rng.random(depth.shape) < 0.75
        valid = mask & np.isfinite(depth)
        band = 2 * 1.4826
        stats = _statistics._local_stats(depth, valid, window, band=band)
        for n, (y, x) in enumerate(zip(*np.nonzero(valid))):
            values = _window_values(depth, mask, y, x, window)
            median = np.median(values)
            mad = np.median(np.abs(values - median))
            assert stats.count[n] == values.size
            np.testing.assert_allclose(stats.median[n], median, rtol=1e-7)
            np.testing.assert_allclose(stats.mad[n], mad, rtol=1e-6, atol=1e-4)
            limit = np.float32(band) * stats.mad[n]
            assert stats.in_band[n] == np.count_nonzero(np.abs(values - stats.median[n]) <= limit)

    def test_even_count_averages_the_middle_values(self):
        depth = np.array([[1.0, 2.0, 10.0, 20.0]], dtype=np.float32)
        stats = _statistics._local_stats(depth, np.ones(depth.shape, bool), 7)
        np.testing.assert_array_equal(stats.median, [6.0] * 4)
        np.testing.assert_array_equal(stats.mad, [4.5] * 4)  # median of 5, 4, 4, 14

    @pytest.mark.parametrize("window", [5, 11])
    def test_matches_brute_force_on_long_rows(self, window):
        # rows longer than one batch of lanes, valid runs starting late or
        # ending early, empty rows
        rng = np.random.default_rng(20 + window)
        depth = rng.normal(1000, 5, (9, 230)).astype(np.float32)
        mask = rng.random(depth.shape) < 0.8
        mask[2] = False
        mask[4, :150] = False
        mask[6, 70:] = False
        valid = mask & np.isfinite(depth)
        stats = _statistics._local_stats(depth, valid, window, band=2.5)
        for n, (y, x) in enumerate(zip(*np.nonzero(valid))):
            values = _window_values(depth, mask, y, x, window)
            median = np.median(values)
            assert stats.count[n] == values.size
            np.testing.assert_allclose(stats.median[n], median, rtol=1e-7)
            np.testing.assert_allclose(stats.mad[n], np.median(np.abs(values - median)), rtol=1e-6, atol=1e-4)

    @needs_two_threads
    def test_thread_count_does_not_change_the_answer(self):
        depth, mask = _scene(shape=(60, 150))
        valid = mask & np.isfinite(depth)
        one = _with_threads(1, _statistics._local_stats, depth, valid, 11, band=3.0)
        two = _with_threads(2, _statistics._local_stats, depth, valid, 11, band=3.0)
        for a, b in zip(one, two):
            np.testing.assert_array_equal(a, b)

    def test_median_only(self):
        depth, mask = _scene()
        valid = mask & np.isfinite(depth)
        full = _statistics._local_stats(depth, valid, 7)
        median_only = _statistics._local_stats(depth, valid, 7, with_mad=False)
        assert median_only.mad is None and median_only.in_band is None
        np.testing.assert_array_equal(median_only.median, full.median)
        np.testing.assert_array_equal(median_only.count, full.count)

    def test_box_sum_is_zero_padded(self):
        image = np.arange(30, dtype=np.float64).reshape(5, 6)
        padded = np.pad(image, 1)
        expected = sum(padded[i : i + 5, j : j + 6] for i in range(3) for j in range(3))
        np.testing.assert_array_equal(_statistics._box_sum(image, 3), expected)


# --------------------------------------------------------------------------
# V5


def _row(values: list[float]) -> tuple[np.ndarray, np.ndarray]:
    """One branch row of the given values, plus an out-of-mask junk row."""
    depth = np.array([values, [np.nan] * len(values)], dtype=np.float32)
    depth[1, 0] = 1e6
    mask = np.zeros(depth.shape, dtype=bool)
    mask[0] = True
    return depth, mask


class TestIqrOutliers:
    # Round 1 (Q1 = 2.75, Q3 = 8.25, fence 16.5) removes 1000 -> 5.5; round 2
    # (Q3 = 7.25, fence 14) then catches 16 -> 5.25; round 3 finds nothing.
    values = [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 16, 1000]

    def test_one_round(self):
        depth, mask = _row(self.values)
        out = iqr_outliers(depth, mask, max_rounds=1)
        np.testing.assert_array_equal(out[0], [*range(10), 16, 5.5])

    @pytest.mark.parametrize("rounds", [2, 3, 10])
    def test_later_rounds_use_updated_statistics(self, rounds):
        depth, mask = _row(self.values)
        out = iqr_outliers(depth, mask, max_rounds=rounds)
        np.testing.assert_array_equal(out[0], [*range(10), 5.25, 5.5])

    def test_alpha_widens_the_fences(self):
        depth, mask = _row(self.values)
        out = iqr_outliers(depth, mask, alpha=200.0)
        np.testing.assert_array_equal(out[0], self.values)


class TestZscoreOutliers:
    # mean 14.5, sigma 19.6: z(100) = 4.4, z(10) = 0.23
    values = [10.0] * 19 + [100.0]

    @pytest.mark.parametrize(("replace", "expected"), [("median", 10.0), ("mean", 14.5)])
    def test_outlier_replaced(self, replace, expected):
        depth, mask = _row(self.values)
        out = zscore_outliers(depth, mask, replace=replace)
        np.testing.assert_array_equal(out[0], [10.0] * 19 + [expected])

    def test_threshold(self):
        depth, mask = _row(self.values)
        np.testing.assert_array_equal(zscore_outliers(depth, mask, threshold=4.5)[0], self.values)

    def test_single_pass(self):
        # After 100 -> 10, the 12 would be an outlier of the new statistics.
        values = [10.0] * 30 + [12.0, 100.0]
        depth, mask = _row(values)
        out = zscore_outliers(depth, mask)
        np.testing.assert_array_equal(out[0], [10.0] * 30 + [12.0, 10.0])

    def test_bad_replace(self):
        depth, mask = _row(self.values)
        with pytest.raises(ValueError, match="replace"):
            zscore_outliers(depth, mask, replace="mode")


def _ramp(shape: tuple[int, int] = (21, 25)) -> np.ndarray:
    yy, xx = np.mgrid[: shape[0], : shape[1]]
    return (1000 + 1.0 * xx + 0.37 * yy).astype(np.float32)


class TestLocalOutliers:
    def test_spike_on_a_ramp_is_the_only_change(self):
        depth = _ramp()
        mask = np.ones(depth.shape, dtype=bool)
        depth[10, 12] += 400
        out = local_outliers(depth, mask)
        expected = depth.copy()
        expected[10, 12] = np.median(_window_values(depth, mask, 10, 12, 7))
        np.testing.assert_array_equal(out, expected)

    def test_beta(self):
        depth = _ramp()
        mask = np.ones(depth.shape, dtype=bool)
        depth[10, 12] += 400
        # sigma of the spiked window is 400 * sqrt(48) / 49 ~ 57 -> |dev| < 8 sigma
        np.testing.assert_array_equal(local_outliers(depth, mask, beta=8.0), depth)

    def test_window_only_uses_mask(self):
        depth = _ramp()
        mask = np.ones(depth.shape, dtype=bool)
        mask[:, 14:] = False
        depth[:, 14:] = 5000.0  # another branch right next to this one
        depth[10, 13] += 400
        out = local_outliers(depth, mask)
        assert out[10, 13] == np.median(_window_values(depth, mask, 10, 13, 7))
        others = np.ones(depth.shape, dtype=bool)
        others[10, 13] = False
        np.testing.assert_array_equal(out[others], depth[others])


class TestMedianSmooth:
    @pytest.mark.parametrize("window", [3, 5])
    def test_matches_brute_force(self, window):
        depth, mask = _scene(seed=3)
        out = median_smooth(depth, mask, window=window)
        valid = mask & np.isfinite(depth)
        for y, x in zip(*np.nonzero(valid)):
            assert out[y, x] == np.median(_window_values(depth, mask, y, x, window))

    def test_keeps_a_step_and_removes_a_spike(self):
        depth = np.full((12, 16), 1000.0, dtype=np.float32)
        depth[:, 8:] = 1500.0
        depth[5, 3] = 1200.0
        out = median_smooth(depth, np.ones(depth.shape, dtype=bool))
        expected = np.full((12, 16), 1000.0, dtype=np.float32)
        expected[:, 8:] = 1500.0
        np.testing.assert_array_equal(out, expected)


# --------------------------------------------------------------------------
# V6


class TestMadGlobal:
    def test_planted_outliers_replaced_inliers_alone(self):
        rng = np.random.default_rng(1)
        depth = (1000 + rng.uniform(-2, 2, (30, 40))).astype(np.float32)
        mask = np.ones(depth.shape, dtype=bool)
        mask[:, :3] = False
        planted = [(4, 10), (20, 33), (11, 25)]
        for (y, x), offset in zip(planted, (50.0, -40.0, 25.0)):
            depth[y, x] += offset
        median = np.float32(np.median(depth[mask].astype(np.float64)))
        out = mad_global(depth, mask)
        inliers = mask.copy()
        for y, x in planted:
            assert out[y, x] == median
            inliers[y, x] = False
        np.testing.assert_array_equal(_bits(out[inliers]), _bits(depth[inliers]))

    # Round 1: median 7, MAD 4 -> the 100s go, 22 (m = 2.5) stays; round 2:
    # MAD 2 -> 22 (m = 5.1) goes too.
    values = [*range(11), 22, 100, 100, 100]

    def test_one_round(self):
        depth, mask = _row(self.values)
        out = mad_global(depth, mask, max_rounds=1)
        np.testing.assert_array_equal(out[0], [*range(11), 22, 7, 7, 7])

    def test_later_rounds_use_updated_statistics(self):
        depth, mask = _row(self.values)
        out = mad_global(depth, mask)
        np.testing.assert_array_equal(out[0], [*range(11), 7, 7, 7, 7])

    def test_tau(self):
        depth, mask = _row(self.values)
        np.testing.assert_array_equal(mad_global(depth, mask, tau_mad=20.0)[0], self.values)


def _two_planes(seed: int) -> tuple[np.ndarray, np.ndarray]:
    depth = _plane((30, 40), seed, noise=2.0)
    depth[:, 20:] += 500
    return depth, np.ones(depth.shape, dtype=bool)


def _flying_cluster() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A noisy plane at 1 m with a 5x5 patch of flying pixels 300 mm behind it."""
    depth = _plane((40, 60), seed=1, noise=2.0)
    cluster = np.zeros(depth.shape, dtype=bool)
    cluster[18:23, 28:33] = True
    depth[cluster] += 300.0
    return depth, np.ones(depth.shape, dtype=bool), cluster


READINGS = ["density", "window", "neighbours"]


class TestSpatialConsensus:
    @pytest.mark.parametrize("consensus", READINGS)
    def test_isolated_spike_replaced(self, consensus):
        depth = _plane((30, 40), seed=2, noise=2.0)
        mask = np.ones(depth.shape, dtype=bool)
        depth[15, 20] = 1060.0  # plausible branch-wide, but alone
        out = spatial_consensus(depth, mask, consensus=consensus)
        assert out[15, 20] == np.median(_window_values(depth, mask, 15, 20, 11))

    @pytest.mark.parametrize("consensus", READINGS)
    def test_real_depth_step_kept(self, consensus):
        depth, mask = _two_planes(seed=3)
        out = spatial_consensus(depth, mask, consensus=consensus)
        side = np.where(np.arange(40) < 20, 1000.0, 1500.0)
        assert np.all(np.abs(out - side) < 20), "a pixel moved to the other plane"
        np.testing.assert_array_equal(out[:, 18:22], depth[:, 18:22])

    def test_no_consensus_no_replacement(self):
        depth = _plane((30, 40), seed=2, noise=2.0)
        mask = np.ones(depth.shape, dtype=bool)
        depth[15, 20] = 1060.0
        # some noisy neighbours always fall outside +-2 sigma, so rho < 1
        out = spatial_consensus(depth, mask, min_consensus=1.0)
        assert out[15, 20] == depth[15, 20]

    def test_only_inconsistent_pixels_change(self):
        depth, mask = _scene(seed=4)
        out = spatial_consensus(depth, mask)
        valid = mask & np.isfinite(depth)
        changed = valid & (out != depth)
        assert changed.any()
        for y, x in zip(*np.nonzero(changed)):
            values = _window_values(depth, mask, y, x, 11)
            median = np.median(values)
            sigma = 1.4826 * np.median(np.abs(values - median))
            assert abs(depth[y, x] - median) > 2.0 * sigma
            assert out[y, x] == median

    def test_cluster_removed_that_local_mad_keeps(self):
        depth, mask, cluster = _flying_cluster()
        out = spatial_consensus(depth, mask)
        assert np.all(np.abs(out[cluster] - 1000.0) < 10.0), "a flying pixel of the cluster survived"
        kept = local_mad(depth, mask)[cluster] == depth[cluster]
        assert kept.sum() >= 5, "local MAD (7x7) alone removes a 5x5 cluster: the toy shows nothing"

    def test_density_rho_and_gamma_change_the_output(self):
        depth, mask, _ = _flying_cluster()
        by_rho = [spatial_consensus(depth, mask, min_consensus=r) for r in (0.3, 0.5, 0.7, 0.9)]
        changed = [int((out != depth).sum()) for out in by_rho]
        assert changed == sorted(changed, reverse=True) and len(set(changed)) == 4, changed
        by_gamma = [int((spatial_consensus(depth, mask, gamma=g) != depth).sum()) for g in (1.5, 2.0, 3.0)]
        assert len(set(by_gamma)) == 3, by_gamma

    def test_density_counts_neighbours_against_the_pixel(self):
        # Eq. (consistent) in i's window and farther than gamma*sigma from Z_i, over all neighbours
        depth, mask, _ = _flying_cluster()
        rho = 0.7
        out = spatial_consensus(depth, mask, min_consensus=rho)
        for y, x in [(20, 30), (18, 28), (5, 5), (19, 31)]:
            values = _window_values(depth, mask, y, x, 11)
            median = np.median(values)
            sigma = 1.4826 * np.median(np.abs(values - median))
            others = np.delete(values, np.flatnonzero(values == depth[y, x])[:1])
            agree = (np.abs(others - median) <= 2.0 * sigma) & (np.abs(others - depth[y, x]) > 2.0 * sigma)
            outlier = abs(depth[y, x] - median) > 2.0 * sigma and agree.mean() >= rho
            assert (out[y, x] != depth[y, x]) == outlier, (y, x)

    def test_density_in_bounded_chunks_is_the_same(self, monkeypatch):
        depth, mask = _scene(seed=7)
        whole = spatial_consensus(depth, mask)
        monkeypatch.setattr(_local, "_GATHER_VALUES", 121 * 3)  # three windows at a time
        np.testing.assert_array_equal(spatial_consensus(depth, mask), whole)

    def test_window_reading_is_vacuous(self):
        # the reading the issue found: rho_i >= 0.5 always, so min_consensus up to 0.5 decides nothing
        depth, mask, _ = _flying_cluster()
        outs = [spatial_consensus(depth, mask, min_consensus=r, consensus="window") for r in (0.0, 0.3, 0.5)]
        np.testing.assert_array_equal(outs[0], outs[1])
        np.testing.assert_array_equal(outs[0], outs[2])

    def test_bad_consensus(self):
        depth, mask = _two_planes(seed=3)
        with pytest.raises(ValueError, match="consensus"):
            spatial_consensus(depth, mask, consensus="global")


class TestLocalMad:
    def test_local_spike_replaced_inliers_alone(self):
        rng = np.random.default_rng(6)
        depth = (_ramp() + rng.uniform(-0.5, 0.5, _ramp().shape)).astype(np.float32)
        mask = np.ones(depth.shape, dtype=bool)
        depth[8, 9] += 15.0  # well inside the branch's range, locally off
        out = local_mad(depth, mask)
        expected = depth.copy()
        expected[8, 9] = np.median(_window_values(depth, mask, 8, 9, 7))
        np.testing.assert_array_equal(out, expected)

    def test_tau(self):
        rng = np.random.default_rng(6)
        depth = (_ramp() + rng.uniform(-0.5, 0.5, _ramp().shape)).astype(np.float32)
        depth[8, 9] += 15.0
        out = local_mad(depth, np.ones(depth.shape, dtype=bool), tau_l=100.0)
        np.testing.assert_array_equal(out, depth)


class TestGuidanceImage:
    def test_channels_against_skimage(self):
        rng = np.random.default_rng(7)
        image = rng.integers(0, 256, (9, 11, 3), dtype=np.uint8)
        lab = rgb2lab(image)
        gray = image @ np.array([0.299, 0.587, 0.114]) / 255
        references = [gray, lab[..., 0] / 100, (lab[..., 1] + 128) / 255, (lab[..., 2] + 128) / 255]
        for k, reference in enumerate(references):
            weights = [0.0] * 4
            weights[k] = 1.0
            np.testing.assert_allclose(guidance_image(image, weights=weights), reference, atol=2e-3)

    def test_default_weights(self):
        image = np.array([[[255, 255, 255], [0, 0, 0]]], dtype=np.uint8)
        out = guidance_image(image)
        assert out.dtype == np.float32 and out.shape == (1, 2)
        np.testing.assert_allclose(out, [[0.7 + 0.3 * 128 / 255, 0.3 * 128 / 255]], atol=1e-5)

    def test_weights_are_normalised(self):
        image = np.random.default_rng(8).integers(0, 256, (5, 6, 3), dtype=np.uint8)
        np.testing.assert_allclose(guidance_image(image, weights=(0.8, 0.6, 0.3, 0.3)), guidance_image(image), rtol=1e-6)

    @pytest.mark.parametrize(
        "weights",
        [(0.5, 0.5, 0.0), (0.4, 0.3, 0.15, -0.15), (0, 0, 0, 0), (0.4, math.nan, 0.1, 0.1), "abcd"],
    )
    def test_bad_weights(self, weights):
        with pytest.raises(ValueError, match="weights"):
            guidance_image(np.zeros((2, 2, 3), np.uint8), weights=weights)

    @pytest.mark.parametrize("image", [np.zeros((2, 2, 3), np.float32), np.zeros((2, 2), np.uint8)])
    def test_bad_image(self, image):
        with pytest.raises(ValueError, match="image"):
            guidance_image(image)


def _box(y: int, x: int, radius: int) -> tuple[slice, slice]:
    return slice(max(0, y - radius), y + radius + 1), slice(max(0, x - radius), x + radius + 1)


def _guided_reference(depth, mask, guidance, radius, eps):
    """Masked He et al. guided filter, window by window."""
    valid = mask & np.isfinite(depth)
    h, w = depth.shape
    a = np.zeros((h, w))
    b = np.zeros((h, w))
    for y, x in zip(*np.nonzero(valid)):
        box = _box(y, x, radius)
        keep = valid[box]
        i, p = guidance[box][keep].astype(np.float64), depth[box][keep].astype(np.float64)
        a[y, x] = (np.mean(i * p) - i.mean() * p.mean()) / (i.var() + eps)
        b[y, x] = p.mean() - a[y, x] * i.mean()
    out = depth.astype(np.float64)
    for y, x in zip(*np.nonzero(valid)):
        box = _box(y, x, radius)
        keep = valid[box]
        out[y, x] = a[box][keep].mean() * guidance[y, x] + b[box][keep].mean()
    return out


class TestGuidedFilter:
    def test_matches_window_by_window_reference(self):
        depth, mask = _scene(seed=5, shape=(12, 14))
        guidance = _guidance(depth.shape)
        out = guided_filter(depth, mask, guidance, radius=2, eps=0.01)
        valid = mask & np.isfinite(depth)
        reference = _guided_reference(depth, mask, guidance, 2, 0.01)
        np.testing.assert_allclose(out[valid], reference[valid], rtol=0, atol=1e-3)

    def _edge(self):
        depth = _plane((30, 40), seed=4, noise=1.0)
        depth[:, 20:] += 100
        guidance = np.full(depth.shape, 0.2, dtype=np.float32)
        guidance[:, 20:] = 0.8
        return depth, np.ones(depth.shape, dtype=bool), guidance

    def test_keeps_a_depth_edge_on_a_colour_edge(self):
        depth, mask, guidance = self._edge()
        out = guided_filter(depth, mask, guidance)
        side = np.where(np.arange(40) < 20, 1000.0, 1100.0)
        assert np.max(np.abs(out - side)) < 10  # eps blurs a 100 mm step by a few mm

    def test_flat_guidance_blurs_the_same_edge(self):
        depth, mask, _ = self._edge()
        out = guided_filter(depth, mask, np.full(depth.shape, 0.5))
        side = np.where(np.arange(40) < 20, 1000.0, 1100.0)
        assert np.max(np.abs(out - side)) > 30

    def test_smooths_noise_on_a_flat_region(self):
        depth = _plane((40, 40), seed=5, noise=5.0)
        guidance = np.full(depth.shape, 0.5, dtype=np.float32)
        out = guided_filter(depth, np.ones(depth.shape, dtype=bool), guidance)
        assert out[5:-5, 5:-5].std() < 0.3 * depth[5:-5, 5:-5].std()

    def test_zero_eps_flat_guidance_is_a_masked_box_mean(self):
        # flat guidance: a = 0 (not 0/0), so q is the mean of window means
        depth, mask = _scene(seed=6, shape=(10, 12))
        out = guided_filter(depth, mask, np.full(depth.shape, 0.5), radius=1, eps=0.0)
        valid = mask & np.isfinite(depth)
        means = np.full(depth.shape, np.nan)
        for y, x in zip(*np.nonzero(valid)):
            means[y, x] = _window_values(depth, mask, y, x, 3).astype(np.float64).mean()
        for y, x in zip(*np.nonzero(valid)):
            expected = _window_values(means, mask, y, x, 3).mean()
            np.testing.assert_allclose(out[y, x], expected, atol=1e-3)

    def test_bad_guidance(self):
        depth, mask = _scene(shape=(10, 12))
        with pytest.raises(ValueError, match="guidance"):
            guided_filter(depth, mask, np.zeros((10, 13)))
        guidance = np.zeros((10, 12))
        guidance[mask] = np.nan
        with pytest.raises(ValueError, match="guidance"):
            guided_filter(depth, mask, guidance)


def _bilateral_reference(depth, mask, sigma_d, sigma_s, radius, disc):
    valid = mask & np.isfinite(depth)
    out = depth.astype(np.float64)
    for y, x in zip(*np.nonzero(valid)):
        num = den = 0.0
        for v in range(y - radius, y + radius + 1):
            for u in range(x - radius, x + radius + 1):
                inside = 0 <= v < depth.shape[0] and 0 <= u < depth.shape[1]
                distance2 = (v - y) ** 2 + (u - x) ** 2
                if not inside or not valid[v, u] or (disc and distance2 > radius**2):
                    continue
                spatial = math.exp(-distance2 / (2 * sigma_s**2))
                rng = math.exp(-((float(depth[v, u]) - float(depth[y, x])) ** 2) / (2 * sigma_d**2))
                num += spatial * rng * float(depth[v, u])
                den += spatial * rng
        out[y, x] = num / den
    return out


class TestAdaptiveBilateral:
    @pytest.mark.parametrize("footprint", ["disc", "square"])
    def test_matches_the_equation(self, footprint):
        depth, mask = _scene(seed=7, shape=(12, 15))
        valid = mask & np.isfinite(depth)
        out = adaptive_bilateral(depth, mask, sigma_s=2.0, radius=3, footprint=footprint)
        sigma_d = branch_sigma_d(depth, mask)
        reference = _bilateral_reference(depth, mask, sigma_d, 2.0, 3, footprint == "disc")
        np.testing.assert_allclose(out[valid], reference[valid], rtol=0, atol=2e-3)

    def test_matches_the_equation_across_row_blocks(self):
        # taller than several of the kernel's row blocks
        depth, mask = _scene(seed=11, shape=(3 * _bilateral._BILATERAL_BLOCK + 5, 14))
        valid = mask & np.isfinite(depth)
        out = adaptive_bilateral(depth, mask, sigma_s=2.0, radius=3)
        reference = _bilateral_reference(depth, mask, branch_sigma_d(depth, mask), 2.0, 3, True)
        np.testing.assert_allclose(out[valid], reference[valid], rtol=0, atol=2e-3)

    def test_float32_exponential_is_accurate(self):
        from stages._kernels import _exp_nonpositive

        @numba.njit
        def exp_all(t, out):
            for i in range(t.size):
                out[i] = _exp_nonpositive(t[i])

        t = -np.concatenate([np.linspace(0, 90, 200_001), [1e3, 1e36]]).astype(np.float32)
        got = np.empty_like(t)
        exp_all(t, got)
        exact = np.exp(t.astype(np.float64))
        normal = t >= -87
        np.testing.assert_allclose(got[normal], exact[normal], rtol=2.5e-7, atol=0)
        assert np.all(got[~normal] == 0) and got[0] == 1

    @needs_two_threads
    def test_thread_count_does_not_change_the_answer(self):
        depth, mask = _scene(seed=12, shape=(120, 90))
        one = _with_threads(1, adaptive_bilateral, depth, mask)
        two = _with_threads(2, adaptive_bilateral, depth, mask)
        np.testing.assert_array_equal(_bits(one), _bits(two))

    def test_default_radius_is_two_sigma(self):
        depth, mask = _scene(seed=8, shape=(30, 30))
        default = adaptive_bilateral(depth, mask, sigma_s=2.5)
        explicit = adaptive_bilateral(depth, mask, sigma_s=2.5, radius=5)
        np.testing.assert_array_equal(default, explicit)
        assert not np.array_equal(default, adaptive_bilateral(depth, mask, sigma_s=2.5, radius=4))

    def test_sigma_d_follows_the_branch_mad(self):
        noise = np.random.default_rng(9).normal(0, 1, (20, 30))
        mask = np.ones(noise.shape, dtype=bool)
        mask[:4] = False
        narrow = (1000 + 3 * noise).astype(np.float32)
        wide = (1000 + 6 * noise).astype(np.float32)
        values = narrow[mask].astype(np.float64)
        mad = np.median(np.abs(values - np.median(values)))
        assert branch_sigma_d(narrow, mask) == pytest.approx(1.5 * 1.4826 * mad, rel=1e-9)
        sigma_d = branch_sigma_d(narrow, mask)
        assert branch_sigma_d(wide, mask) == pytest.approx(2 * sigma_d, rel=1e-4)
        assert branch_sigma_d(narrow, mask, alpha_d=3.0) == pytest.approx(2 * sigma_d)
        assert math.isnan(branch_sigma_d(narrow, np.zeros_like(mask)))

    def test_reduces_noise_on_a_plane(self):
        depth = _plane((40, 50), seed=10, noise=5.0)
        out = adaptive_bilateral(depth, np.ones(depth.shape, dtype=bool))
        assert out.std() < 0.5 * depth.std()
        assert abs(float(out.mean()) - float(depth.mean())) < 0.5


# --------------------------------------------------------------------------
# parameter validation

_DEPTH, _MASK = _scene(shape=(8, 9))
_GUIDE = _guidance((8, 9))

BAD_PARAMETERS = [
    (iqr_outliers, {"alpha": 0.0}, "alpha"),
    (iqr_outliers, {"max_rounds": 0}, "max_rounds"),
    (iqr_outliers, {"max_rounds": 2.0}, "max_rounds"),
    (zscore_outliers, {"threshold": -1.0}, "threshold"),
    (local_outliers, {"window": 4}, "window"),
    (local_outliers, {"window": 0}, "window"),
    (local_outliers, {"beta": 0}, "beta"),
    (median_smooth, {"window": 6}, "window"),
    (median_smooth, {"window": True}, "window"),
    (median_smooth, {"window": 5.0}, "window"),
    (mad_global, {"tau_mad": 0.0}, "tau_mad"),
    (mad_global, {"tau_mad": math.inf}, "tau_mad"),
    (mad_global, {"max_rounds": -1}, "max_rounds"),
    (spatial_consensus, {"window": 10}, "window"),
    (spatial_consensus, {"gamma": -2.0}, "gamma"),
    (spatial_consensus, {"min_consensus": 1.5}, "min_consensus"),
    (spatial_consensus, {"min_consensus": -0.1}, "min_consensus"),
    (local_mad, {"window": -7}, "window"),
    (local_mad, {"tau_l": 0.0}, "tau_l"),
    (local_mad, {"tau_l": math.nan}, "tau_l"),
    (adaptive_bilateral, {"alpha_d": 0.0}, "alpha_d"),
    (adaptive_bilateral, {"sigma_s": 0.0}, "sigma_s"),
    (adaptive_bilateral, {"sigma_s": -7.0}, "sigma_s"),
    (adaptive_bilateral, {"radius": 0}, "radius"),
    (adaptive_bilateral, {"footprint": "circle"}, "footprint"),
    (branch_sigma_d, {"alpha_d": -1.0}, "alpha_d"),
]


class TestBadParameters:
    @pytest.mark.parametrize(
        ("func", "kwargs", "name"),
        BAD_PARAMETERS,
        ids=[f"{f.__name__}-{n}" for f, _, n in BAD_PARAMETERS],
    )
    def test_raises_naming_the_parameter(self, func, kwargs, name):
        with pytest.raises(ValueError, match=name) as info:
            func(_DEPTH, _MASK, **kwargs)
        assert repr(next(iter(kwargs.values()))) in str(info.value)

    @pytest.mark.parametrize(
        ("kwargs", "name"),
        [({"eps": -0.01}, "eps"), ({"radius": 0}, "radius"), ({"radius": 1.5}, "radius")],
    )
    def test_guided_filter(self, kwargs, name):
        with pytest.raises(ValueError, match=name):
            guided_filter(_DEPTH, _MASK, _GUIDE, **kwargs)
