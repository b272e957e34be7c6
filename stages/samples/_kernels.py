"""Compiled kernel of :mod:`stages.samples`: the lattice value noise the
synthetic scenes' textures are made of (set-up and the kernels' contract:
:mod:`stages._numba`).
"""

from __future__ import annotations

import math

import numpy as np
from numba import prange

from stages._numba import jit_parallel

__all__ = ["value_noise"]

# ------------------------------------------------------ lattice value noise

_U32 = np.uint64(0xFFFFFFFF)


@jit_parallel
def value_noise(coords, multipliers, period, seed, out):
    """Lattice value noise of every point, times 2^24, into ``out`` (float32, (n,)).

    ``coords`` (d, n) float64 are the points (a float32 caller's values
    widened exactly: the fractional part of a float is exact in its own
    format, so it is the same in either); ``multipliers`` (d,) uint32 spread
    each axis's lattice index over the hash; ``period`` (n,) int32 wraps the
    last axis's index where it is positive; ``seed`` (n,) uint32. The
    smoothstep weights are float32, the corners visited in
    ``itertools.product((0, 1), repeat=d)`` order and the weights multiplied
    axis by axis, the numpy expression's order. The 32-bit hash is computed
    in 64-bit integers masked to 32 bits (numba widens small integers).
    """
    d = coords.shape[0]
    n = out.shape[0]
    three, two, one = np.float32(3.0), np.float32(2.0), np.float32(1.0)
    for j in prange(n):
        lo = np.empty(d, np.uint64)
        hi = np.empty(d, np.uint64)
        w_lo = np.empty(d, np.float32)
        w_hi = np.empty(d, np.float32)
        for i in range(d):
            x = coords[i, j]
            floor = math.floor(x)
            f = np.float32(x - floor)
            w = np.float32(np.float32(f * f) * np.float32(three - np.float32(two * f)))
            cell_lo = np.int64(np.int32(floor))
            cell_hi = cell_lo + 1
            if i == d - 1 and period[j] > 0:
                if cell_lo >= period[j]:
                    cell_lo -= period[j]
                if cell_hi >= period[j]:
                    cell_hi -= period[j]
            mult = np.uint64(multipliers[i])
            lo[i] = (np.uint64(cell_lo & 0xFFFFFFFF) * mult) & _U32
            hi[i] = (np.uint64(cell_hi & 0xFFFFFFFF) * mult) & _U32
            w_lo[i] = np.float32(one - w)
            w_hi[i] = w
        total = np.float32(0.0)
        for corner in range(1 << d):
            h = np.uint64(seed[j])
            weight = np.float32(1.0)
            for i in range(d):
                upper = (corner >> (d - 1 - i)) & 1
                h ^= hi[i] if upper else lo[i]
                wi = w_hi[i] if upper else w_lo[i]
                weight = wi if i == 0 else np.float32(weight * wi)
            h = ((h ^ (h >> np.uint64(16))) * np.uint64(0x7FEB352D)) & _U32
            h = ((h ^ (h >> np.uint64(15))) * np.uint64(0x846CA68B)) & _U32
            h ^= h >> np.uint64(16)
            total = np.float32(total + np.float32(weight * np.float32(h >> np.uint64(8))))
        out[j] = total
