"""Compiled kernels of :mod:`stages.geometry`: the profiles across a silhouette's edges, sampled bilinearly and
averaged along the path in one pass, and the bootstrap's scatter matrices (set-up and the kernels' contract:
:mod:`stages._numba`)."""

from __future__ import annotations

import numpy as np
from numba import prange

from stages._numba import jit, jit_parallel

__all__ = ["edge_profiles", "scatter_matrices"]


@jit
def _band_sum(values, n):
    """The sum of ``values[:n]`` in numpy's pairwise order (``np.add.reduce`` of a contiguous row): in order from
    0 below 8 values; else eight running sums over blocks of 8, combined as a tree, then the rest in order.
    ``n`` is at most 128 (numpy splits longer rows in halves first)."""
    if n < 8:
        total = 0.0
        for i in range(n):
            total += values[i]
        return total
    r0, r1, r2, r3, r4, r5, r6, r7 = values[0], values[1], values[2], values[3], values[4], values[5], values[6], values[7]
    i = 8
    while i < n - n % 8:
        r0 += values[i]
        r1 += values[i + 1]
        r2 += values[i + 2]
        r3 += values[i + 3]
        r4 += values[i + 4]
        r5 += values[i + 5]
        r6 += values[i + 6]
        r7 += values[i + 7]
        i += 8
    total = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        total += values[i]
        i += 1
    return total


@jit_parallel
def edge_profiles(image, inside, path, normal, tangent, s, along, sign, profile, mask, outside):
    """The colour and mask profiles across a silhouette at each path pixel, each position averaged over a band.

    For path pixel i and position k the band's points are ``path[i] + sign * s[k] * normal[i] + along[j] *
    tangent[i]`` (that order of operations). ``profile[i, k, c]`` is the mean over the band of channel c of
    ``image`` (H, W, C, any numeric dtype) sampled bilinearly as ``scipy.ndimage.map_coordinates(...,
    order=1, mode="nearest")``; ``mask[i, k]`` the mean of ``inside`` (H, W) as ``mode="constant"`` (0 at a point
    beyond the pixel centres); ``outside[i, k]`` whether a band point leaves the frame (beyond half a pixel
    past the edge pixels' centres). To the bit: the weights ``1 - x`` and ``1 - (1 - x)`` of the fractional
    part x, the taps clamped to the image (as floats first, so that a far point never converts beyond int64's
    range), the four products summed in C order from 0, each the value times the row's weight times the
    column's, and the band's mean numpy's (:func:`_band_sum`, then divided by its length).
    """
    h, w, channels = image.shape
    n, positions = mask.shape
    band = along.shape[0]
    for i in prange(n):
        samples = np.empty((channels + 1, band))
        for k in range(positions):
            leaves = False
            for j in range(band):
                r = path[i, 0] + sign * s[k] * normal[i, 0] + along[j] * tangent[i, 0]
                c = path[i, 1] + sign * s[k] * normal[i, 1] + along[j] * tangent[i, 1]
                leaves |= not (r >= -0.5 and r <= h - 0.5 and c >= -0.5 and c <= w - 0.5)
                floor_r, floor_c = np.floor(r), np.floor(c)  # floats: math.floor gives an integer, which overflows
                wr0 = 1.0 - (r - floor_r)
                wc0 = 1.0 - (c - floor_c)
                wr1 = 1.0 - wr0
                wc1 = 1.0 - wc0
                row = int(min(max(floor_r, -1.0), float(h)))
                col = int(min(max(floor_c, -1.0), float(w)))
                r0, r1 = min(max(row, 0), h - 1), min(max(row + 1, 0), h - 1)
                c0, c1 = min(max(col, 0), w - 1), min(max(col + 1, 0), w - 1)
                for ch in range(channels):
                    t = 0.0
                    t += image[r0, c0, ch] * wr0 * wc0
                    t += image[r0, c1, ch] * wr0 * wc1
                    t += image[r1, c0, ch] * wr1 * wc0
                    t += image[r1, c1, ch] * wr1 * wc1
                    samples[ch, j] = t
                t = 0.0
                if r >= 0 and r <= h - 1 and c >= 0 and c <= w - 1:
                    t += inside[r0, c0] * wr0 * wc0
                    t += inside[r0, c1] * wr0 * wc1
                    t += inside[r1, c0] * wr1 * wc0
                    t += inside[r1, c1] * wr1 * wc1
                samples[channels, j] = t
            for ch in range(channels):
                profile[i, k, ch] = _band_sum(samples[ch], band) / band
            mask[i, k] = _band_sum(samples[channels], band) / band
            outside[i, k] = leaves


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
