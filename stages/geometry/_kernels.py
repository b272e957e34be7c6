"""Compiled kernel of :mod:`stages.geometry`: bilinear sampling of an image's channels at many points, the
profiles across a silhouette's edges (set-up and the kernels' contract: :mod:`stages._numba`)."""

from __future__ import annotations

import numpy as np
from numba import prange

from stages._numba import jit_parallel

__all__ = ["bilinear", "scatter_matrices"]


@jit_parallel
def bilinear(image, rows, cols, nearest, out):
    """``out[k, p]``: channel k of ``image`` (H, W, C) float64 at (``rows[p]``, ``cols[p]``), bilinear.

    ``scipy.ndimage.map_coordinates(image[..., k], (rows, cols), order=1, mode=...)`` to the bit, with
    ``mode="nearest"`` if ``nearest`` else ``"constant"`` (``cval`` 0: a point outside the image's
    pixel centres is 0): the weights ``1 - x`` and ``1 - (1 - x)`` of the fractional part ``x``, the taps
    clamped to the image, and the four products summed in C order from 0, each the value times the row's
    weight times the column's. One pass serves every channel.
    """
    h, w, channels = image.shape
    for p in prange(rows.shape[0]):
        r, c = rows[p], cols[p]
        if not nearest and (r < 0 or r > h - 1 or c < 0 or c > w - 1):
            for k in range(channels):
                out[k, p] = 0.0
            continue
        floor_r, floor_c = np.floor(r), np.floor(c)  # floats: math.floor gives an integer, which overflows
        wr0 = 1.0 - (r - floor_r)
        wc0 = 1.0 - (c - floor_c)
        wr1 = 1.0 - wr0
        wc1 = 1.0 - wc0
        # the taps' rows and columns clamped as floats first (a far point's taps are the edge's either way), so
        # none is beyond int64's range when converted
        row = int(min(max(floor_r, -1.0), float(h)))
        col = int(min(max(floor_c, -1.0), float(w)))
        r0, r1 = min(max(row, 0), h - 1), min(max(row + 1, 0), h - 1)
        c0, c1 = min(max(col, 0), w - 1), min(max(col + 1, 0), w - 1)
        for k in range(channels):
            t = 0.0
            t += image[r0, c0, k] * wr0 * wc0
            t += image[r0, c1, k] * wr0 * wc1
            t += image[r1, c0, k] * wr1 * wc0
            t += image[r1, c1, k] * wr1 * wc1
            out[k, p] = t


@jit_parallel
def scatter_matrices(centred, out):
    """``out[r] = centred[r].T @ centred[r]`` for (R, n, d) ``centred``: the scatter matrix of each resample.

    ``np.einsum("rni,rnj->rij", centred, centred)`` to the bit: each entry the products summed over n in
    order from 0, once for both entries of a symmetric pair.
    """
    resamples, n, d = centred.shape
    for r in prange(resamples):
        for i in range(d):
            for j in range(i, d):
                total = 0.0
                for k in range(n):
                    total += centred[r, k, i] * centred[r, k, j]
                out[r, i, j] = total
                out[r, j, i] = total
