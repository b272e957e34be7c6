"""Compiled kernels of :mod:`stages.metrics`: whole-frame passes of the disparity scoring, row by row
(set-up and the kernels' contract: :mod:`stages._numba`)."""

from __future__ import annotations

import math

import numpy as np
from numba import prange

from stages._numba import jit_parallel

__all__ = ["fill_rows", "masked_zncc", "right_view_max"]


@jit_parallel
def fill_rows(values, out):
    """Each run of non-finite values in a row of ``values`` (H, W): the smaller of its two finite
    neighbours, or the one it has at the row's end (NaN in a row with none); into ``out``.

    The smaller is ``np.fmin``'s: the left one unless the right one is smaller (or the left is missing).
    """
    height, width = values.shape
    for y in prange(height):
        x = 0
        left = np.nan
        while x < width:
            v = values[y, x]
            if math.isfinite(v):
                out[y, x] = v
                left = v
                x += 1
                continue
            end = x
            while end < width and not math.isfinite(values[y, end]):
                end += 1
            right = values[y, end] if end < width else np.nan
            fill = left if (left <= right or math.isnan(right)) else right
            for k in range(x, end):
                out[y, k] = fill
            x = end


@jit_parallel
def right_view_max(disparity, out):
    """Move each finite pixel of ``disparity`` (H, W) to column ``rint(x - d)`` of its row in ``out`` (H, W)
    float64, which holds -inf where nothing lands: the largest d wins where several land on one pixel."""
    height, width = disparity.shape
    for y in prange(height):
        for x in range(width):
            d = np.float64(disparity[y, x])
            if math.isfinite(d):
                column = np.rint(x - d)
                # compared before the conversion: a float beyond int64's range has no integer to convert to
                if 0 <= column < width:
                    target = int(column)
                    if d > out[y, target]:
                        out[y, target] = d


@jit_parallel
def masked_zncc(left, right, weight, y0, x0, rows, cols, half, low, count, sum_left, var_left, min_variance, out):
    """ZNCC of pixels (``rows``, ``cols``) of a region at (``y0``, ``x0``) of the frame, whose ``left`` grey
    values and mask ``weight`` (both the region's, float32, left centred on mid-grey) are given, with the
    ``right`` grey frame (centred on mid-grey) at disparities ``low .. low + out.shape[1] - 1``, into ``out``
    (n, D) float32: each window's sums over its mask pixels from summed-area tables of the region.

    ``count``, ``sum_left`` and ``var_left`` are each pixel's window sums of the weight, the weighted left
    and its variance (n x variance of the mean-removed values); ``out`` holds the caller's unmatched score
    where a pixel is not scored (a window leaving the right image, too flat on either side).
    """
    height, width = weight.shape
    n = rows.shape[0]
    for j in prange(out.shape[1]):
        d = low + j
        s_right = np.zeros((height + 1, width + 1))
        s_square = np.zeros((height + 1, width + 1))
        s_cross = np.zeros((height + 1, width + 1))
        for r in range(height):
            row_right = 0.0
            row_square = 0.0
            row_cross = 0.0
            for c in range(width):
                source = x0 + c - d
                w = weight[r, c]
                if source >= 0 and w > 0:
                    b = np.float64(right[y0 + r, source])
                    row_right += w * b
                    row_square += w * b * b
                    row_cross += w * b * np.float64(left[r, c])
                s_right[r + 1, c + 1] = s_right[r, c + 1] + row_right
                s_square[r + 1, c + 1] = s_square[r, c + 1] + row_square
                s_cross[r + 1, c + 1] = s_cross[r, c + 1] + row_cross
        for i in range(n):
            r, c = rows[i], cols[i]
            if x0 + c - half - d < 0 or count[i] <= 0:
                continue
            top, bottom = max(r - half, 0), min(r + half + 1, height)
            first, last = max(c - half, 0), min(c + half + 1, width)
            sb = s_right[bottom, last] - s_right[top, last] - s_right[bottom, first] + s_right[top, first]
            sbb = s_square[bottom, last] - s_square[top, last] - s_square[bottom, first] + s_square[top, first]
            sab = s_cross[bottom, last] - s_cross[top, last] - s_cross[bottom, first] + s_cross[top, first]
            var_right = sbb - sb * sb / count[i]
            if var_left[i] > min_variance * count[i] and var_right > min_variance * count[i]:
                out[i, j] = (sab - sum_left[i] * sb / count[i]) / math.sqrt(var_left[i] * var_right)
