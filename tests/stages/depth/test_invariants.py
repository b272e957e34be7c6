"""What every depth filter of V5 and V6 keeps: a new float32 array, inputs untouched, threads and bits alike; the local statistics kernel; bad parameters refused."""

from __future__ import annotations

import numpy as np
import pytest

from stages.depth import _statistics
from stages.depth._global import mad_global
from stages.depth._guided import guided_filter
from stages.depth._local import local_mad, spatial_consensus
from tests.stages.depth._support import (
    _DEPTH,
    _GUIDE,
    _MASK,
    BAD_PARAMETERS,
    _bits,
    _scene,
    _window_values,
    _with_threads,
    all_functions,
    needs_two_threads,
)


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
