"""V5's depth filters (the paper's Sec. V5): IQR and Z-score outliers, local outliers, the median smooth."""

from __future__ import annotations

import numpy as np
import pytest

from stages.depth._global import iqr_outliers, zscore_outliers
from stages.depth._local import local_outliers, median_smooth
from tests.stages.depth._support import (
    _ramp,
    _row,
    _scene,
    _window_values,
)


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
