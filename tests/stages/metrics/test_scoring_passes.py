"""The whole-frame passes of the disparity scoring compute what their numpy definitions do, to the bit."""

from __future__ import annotations

import numpy as np

from stages.metrics._truth import fill_background
from stages.metrics.scores import right_view


def _fill_rows_by_numpy(values: np.ndarray) -> np.ndarray:
    """Each run of missing values in a row: np.fmin of its nearest finite neighbours along the row."""
    height, width = values.shape
    flat = values.reshape(-1)
    valid = np.isfinite(flat)
    position = np.arange(flat.size)
    before = np.maximum.accumulate(np.where(valid, position, -1))
    after = np.minimum.accumulate(np.where(valid, position, flat.size)[::-1])[::-1]
    row_start = position - position % width
    left = np.where(before >= row_start, flat[np.maximum(before, 0)], np.nan)
    right = np.where(after < row_start + width, flat[np.minimum(after, flat.size - 1)], np.nan)
    return np.where(valid, flat, np.fmin(left, right)).reshape(height, width)


def _right_view_by_numpy(disparity: np.ndarray) -> np.ndarray:
    height, width = disparity.shape
    rows, cols = np.nonzero(np.isfinite(disparity))
    d = disparity[rows, cols].astype(np.float64)
    column = np.rint(cols - d)
    inside = (column >= 0) & (column < width)  # before the cast: a float beyond int64's range has no integer
    target = np.where(inside, column, 0).astype(np.int64)
    out = np.full(height * width, -np.inf)
    np.maximum.at(out, rows[inside] * width + target[inside], d[inside])
    return np.where(np.isfinite(out), out, np.nan).reshape(height, width).astype(np.float32)


def _maps(rng: np.random.Generator):
    for height, width, missing in ((1, 1, 0.5), (3, 9, 0.6), (40, 70, 0.3), (25, 31, 0.97)):
        values = rng.uniform(0.0, 40.0, (height, width)).astype(np.float32)
        values[rng.random((height, width)) < missing] = np.nan
        values[rng.random((height, width)) < 0.02] = np.inf
        values[: max(1, height // 5)] = np.nan  # whole rows without an estimate
        if width % 2:
            values = np.round(values * 2) / 2  # ties
        values.flat[rng.integers(0, values.size, 3)] = [3e38, -3e38, 1e20]  # finite, far beyond int64's range
        yield values


def test_background_fill_is_the_numpy_definition():
    rng = np.random.default_rng(6)
    for values in _maps(rng):
        filled = _fill_rows_by_numpy(values)
        expected = _fill_rows_by_numpy(filled.T).T if np.isnan(filled).any() else filled
        if not np.isfinite(values).any():
            expected = values
        assert np.array_equal(fill_background(values), expected, equal_nan=True)


def test_right_view_is_the_numpy_definition():
    rng = np.random.default_rng(7)
    for values in _maps(rng):
        assert np.array_equal(right_view(values), _right_view_by_numpy(values), equal_nan=True)
