"""Compiled kernels of :mod:`stages.metrics`: whole-frame passes of the disparity scoring, row by row
(set-up and the kernels' contract: :mod:`stages._numba`)."""

from __future__ import annotations

import math

import numpy as np
from numba import prange

from stages._numba import jit_parallel

__all__ = ["fill_rows", "right_view_max"]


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
