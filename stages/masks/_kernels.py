"""Compiled kernels of :mod:`stages.masks`: Lee's thinning (the skeleton of
skeleton-preserving erosion) and the LAB colour model's moments and
Mahalanobis distances (set-up and the kernels' contract: :mod:`stages._numba`).
"""

from __future__ import annotations

import math

import numpy as np
from llvmlite import ir
from numba import types
from numba.extending import intrinsic

from stages._numba import jit

__all__ = ["color_moments", "lee_thin", "mahalanobis"]


# ------------------------------------------------------- Lee thinning


@jit
def _neighbours(flat, i, w):
    """The 8-neighbour code of pixel i: bit n set if neighbour n is foreground.

    Neighbours are numbered row by row: (-1,-1), (-1,0), (-1,1), (0,-1),
    (0,1), (1,-1), (1,0), (1,1). Indices are unsigned, which spares numba's
    negative-index handling on this hot path.
    """
    u = np.uint64(i)
    v = np.uint64(w)
    one = np.uint64(1)
    return (
        np.int64(flat[u - v - one])
        | np.int64(flat[u - v]) << 1
        | np.int64(flat[u - v + one]) << 2
        | np.int64(flat[u - one]) << 3
        | np.int64(flat[u + one]) << 4
        | np.int64(flat[u + v - one]) << 5
        | np.int64(flat[u + v]) << 6
        | np.int64(flat[u + v + one]) << 7
    )


@intrinsic
def _trailing_zeros(typingctx, word):
    def codegen(context, builder, signature, args):
        return builder.cttz(args[0], ir.IntType(1)(1))

    return types.uint64(types.uint64), codegen


@jit
def _set_border(borders, lo, hi, row_words, slot, c):
    """Flag column c in ``slot`` (= direction * height + row)."""
    k = c >> 6
    borders[slot * row_words + k] |= np.uint64(1) << np.uint64(c & 63)
    lo[slot] = min(lo[slot], k)
    hi[slot] = max(hi[slot], k + 1)


@jit
def lee_thin(image, deletable, simple):
    """Thin a 2-D binary image in place, as Lee's algorithm does in 2-D.

    ``image`` is a C-contiguous uint8 array of 0 and 1 with a background
    border of at least one pixel. ``deletable[code]`` says whether a border
    pixel with that 8-neighbour code (see `_neighbours`) is a removal
    candidate (not an end point, Euler invariant and simple) and
    ``simple[code]`` whether it is simple, the test that is repeated, in
    raster order, just before each removal.

    Each pass visits the four border directions in turn (the neighbour
    above, below, right, then left is background); a direction first lists
    its candidates in raster order over the image as it stands, then removes
    those still simple, one after the other. Passes repeat until one
    changes nothing in any direction.

    The border points of each direction (foreground pixels whose neighbour
    that way is background) are kept as bits in per-row 64-bit words, so a
    direction visits only its own border points, within each row's span of
    non-zero words; removing a pixel makes its four neighbours border
    points of the directions facing it.
    """
    h, w = image.shape
    flat = image.reshape(h * w)
    row_words = (w + 63) >> 6
    borders = np.zeros(4 * h * row_words, dtype=np.uint64)
    lo = np.full(4 * h, row_words, dtype=np.int64)
    hi = np.zeros(4 * h, dtype=np.int64)
    steps = (-w, w, 1, -1)
    n_fg = 0
    for r in range(1, h - 1):
        for c in range(1, w - 1):
            i = r * w + c
            if flat[i]:
                n_fg += 1
                for direction in range(4):
                    if flat[i + steps[direction]] == 0:
                        _set_border(borders, lo, hi, row_words, direction * h + r, c)
    # A direction's candidates are distinct foreground pixels.
    cand_rows = np.empty(n_fg, dtype=np.int64)
    cand_cols = np.empty(n_fg, dtype=np.int64)
    unchanged = 0
    while unchanged < 4:
        unchanged = 0
        for direction in range(4):
            n = 0
            for r in range(h):
                slot = direction * h + r
                used_lo = hi[slot]
                used_hi = lo[slot]
                for k in range(lo[slot], hi[slot]):
                    word = borders[slot * row_words + k]
                    if word == 0:
                        continue
                    used_lo = min(used_lo, k)
                    used_hi = k + 1
                    while word:
                        c = (k << 6) + np.int64(_trailing_zeros(word))
                        word &= word - np.uint64(1)
                        if deletable[_neighbours(flat, r * w + c, w)]:
                            cand_rows[n] = r
                            cand_cols[n] = c
                            n += 1
                lo[slot] = used_lo
                hi[slot] = used_hi
            changed = False
            for j in range(n):
                r = cand_rows[j]
                c = cand_cols[j]
                i = r * w + c
                if not simple[_neighbours(flat, i, w)]:
                    continue
                changed = True
                flat[i] = 0
                clear = ~(np.uint64(1) << np.uint64(c & 63))
                for d in range(4):
                    borders[(d * h + r) * row_words + (c >> 6)] &= clear
                # The neighbour above now has background below it, etc.
                if flat[i - w]:
                    _set_border(borders, lo, hi, row_words, h + r - 1, c)
                if flat[i + w]:
                    _set_border(borders, lo, hi, row_words, r + 1, c)
                if flat[i - 1]:
                    _set_border(borders, lo, hi, row_words, 2 * h + r, c - 1)
                if flat[i + 1]:
                    _set_border(borders, lo, hi, row_words, 3 * h + r, c + 1)
            if not changed:
                unchanged += 1


# ------------------------------------------------------------ colour model


@jit
def color_moments(lab, region, mean, scatter):
    r"""Mean and scatter matrix of the CIELAB vectors in ``region``; count.

    ``lab`` is (H, W, 3), ``region`` (H, W) bool; fills ``mean`` (3,) and
    ``scatter`` (3, 3) with :math:`\sum (x - \mu)(x - \mu)^T`, both
    float64, in two passes (the mean first, for accuracy). Scalar code
    throughout: numba compiles it several times faster than array syntax.
    """
    h, w = region.shape
    n = 0
    s0 = s1 = s2 = 0.0
    for y in range(h):
        for x in range(w):
            if region[y, x]:
                n += 1
                s0 += lab[y, x, 0]
                s1 += lab[y, x, 1]
                s2 += lab[y, x, 2]
    m0, m1, m2 = s0 / max(n, 1), s1 / max(n, 1), s2 / max(n, 1)
    c00 = c01 = c02 = c11 = c12 = c22 = 0.0
    for y in range(h):
        for x in range(w):
            if region[y, x]:
                d0 = lab[y, x, 0] - m0
                d1 = lab[y, x, 1] - m1
                d2 = lab[y, x, 2] - m2
                c00 += d0 * d0
                c01 += d0 * d1
                c02 += d0 * d2
                c11 += d1 * d1
                c12 += d1 * d2
                c22 += d2 * d2
    mean[0], mean[1], mean[2] = m0, m1, m2
    scatter[0, 0], scatter[1, 1], scatter[2, 2] = c00, c11, c22
    scatter[0, 1] = scatter[1, 0] = c01
    scatter[0, 2] = scatter[2, 0] = c02
    scatter[1, 2] = scatter[2, 1] = c12
    return n


@jit
def mahalanobis(lab, region, mean, whitening, out):
    """``out[y, x] = |W (lab[y, x] - mean)|`` (float64) where ``region`` is set."""
    h, w = region.shape
    for y in range(h):
        for x in range(w):
            if region[y, x]:
                d0 = lab[y, x, 0] - mean[0]
                d1 = lab[y, x, 1] - mean[1]
                d2 = lab[y, x, 2] - mean[2]
                total = 0.0
                for i in range(3):
                    white = whitening[i, 0] * d0 + whitening[i, 1] * d1 + whitening[i, 2] * d2
                    total += white * white
                out[y, x] = math.sqrt(total)
