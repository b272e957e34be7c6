"""Compiled kernels behind the maths of :mod:`stages.depth` and :mod:`stages.masks`.

numba is imported here, and this module is imported only inside the
functions that need it, so importing the stage modules (and starting the
CLI) stays fast. Every kernel is exact: it computes the same quantity as the
equation its caller documents, in the caller's arithmetic (float32 where the
caller works in float32), and is compiled once into numba's on-disk cache.

Kernels take plain arrays and fill preallocated outputs; validation and
documentation of the maths live with the callers.

References
----------
.. [Knu98] D. E. Knuth, *The Art of Computer Programming*, vol. 3, 2nd ed.,
   Addison-Wesley, 1998: section 5.3.4, networks for sorting (Batcher's
   merge exchange).
"""

from __future__ import annotations

import functools
import math
import os

import numba
import numpy as np
from llvmlite import ir
from numba import prange, types
from numba.extending import intrinsic

__all__ = [
    "bilateral_sums",
    "color_moments",
    "lee_thin",
    "mahalanobis",
    "window_stats",
]

# open3d (the point-cloud stage) loads a TBB older than numba accepts, and
# numba, which tries TBB first, would warn about it before settling on
# OpenMP; trying TBB last picks the same layer without the warning.
if "NUMBA_THREADING_LAYER_PRIORITY" not in os.environ:
    numba.config.THREADING_LAYER_PRIORITY = ["omp", "workqueue", "tbb"]

_jit = numba.njit(cache=True, nogil=True)
_jit_parallel = numba.njit(cache=True, nogil=True, parallel=True)
# Fused multiply-add only (no reassociation or other fast-math licence): a
# polynomial's Horner steps become single, more accurate, instructions.
_FMA = {"contract"}

_F32 = np.float32
# Rows (or row blocks) handed to a thread at a time: rows differ widely in
# work, so they are shared out dynamically rather than in equal halves.
_ROWS_PER_TASK = 4


# --------------------------------------------------------------- float32 exp


@intrinsic
def _int32_bits_as_float32(typingctx, bits):
    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.FloatType())

    return types.float32(types.int32), codegen


# e^t = 2^k e^r with k = round(t / ln 2) and |r| <= ln(2) / 2; ln 2 is split
# into a 9-bit head (k * head is exact) and a tail, so r is accurate to a
# float32 ulp. e^r is its Taylor series to r^7 / 7!, whose truncation error
# (< 1e-8 relative on |r| <= 0.35) is below half a float32 ulp.
_LOG2E = _F32(1.0 / math.log(2.0))
_LN2_HEAD = _F32(355.0 / 512.0)
_LN2_TAIL = _F32(math.log(2.0) - 355.0 / 512.0)
_TAYLOR = tuple(_F32(1.0 / math.factorial(n)) for n in range(8))
_T0, _T1, _T2, _T3, _T4, _T5, _T6, _T7 = _TAYLOR
# Below this e^t < 1.7e-38, at float32's smallest normal numbers, and it is
# returned as 0: every bilateral sum also holds the centre's weight 1, so a
# weight this small could never change it.
_EXP_FLOOR = _F32(-87.0)


# Inlined into the caller's numba IR (not left to LLVM), so that the
# bilateral's weight loop is certain to stay call-free and vectorised.
@numba.njit(cache=True, nogil=True, inline="always", fastmath=_FMA)
def _exp_nonpositive(t):
    """e^t in float32 for t <= 0, to about one ulp; vectorisable (no calls)."""
    clamped = max(t, _EXP_FLOOR)
    k = np.floor(clamped * _LOG2E + _F32(0.5))
    r = (clamped - k * _LN2_HEAD) - k * _LN2_TAIL
    p = _T7 * r + _T6
    p = p * r + _T5
    p = p * r + _T4
    p = p * r + _T3
    p = p * r + _T2
    p = p * r + _T1
    p = p * r + _T0
    scaled = p * _int32_bits_as_float32((np.int32(k) + np.int32(127)) << np.int32(23))
    return scaled if t >= _EXP_FLOOR else _F32(0.0)


# ------------------------------------------------- window median and MAD


@functools.lru_cache(maxsize=16)
def _sorting_network(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Comparators (i < j) of Batcher's odd-even merge sort of n inputs.

    Applying ``x[i], x[j] = min, max`` for every pair in order sorts any
    n values [Knu98]_ (section 5.3.4); n need not be a power of two.
    """
    first, second = [], []
    p = 1
    while p < n:
        k = p
        while k >= 1:
            for j in range(k % p, n - k, 2 * k):
                for i in range(min(k, n - j - k)):
                    if (i + j) // (2 * p) == (i + j + k) // (2 * p):
                        first.append(i + j)
                        second.append(i + j + k)
            k //= 2
        p *= 2
    pairs = (np.array(first, dtype=np.int64), np.array(second, dtype=np.int64))
    for a in pairs:
        a.setflags(write=False)
    return pairs


def window_stats(
    values: np.ndarray,
    valid: np.ndarray,
    window: int,
    *,
    with_mad: bool,
    band: float | None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Median, MAD, count and band count of each valid pixel's window.

    Returns float32 ``median`` and ``mad`` and integer ``count`` and
    ``in_band`` at the valid pixels in row-major order (``mad`` empty
    unless `with_mad`, ``in_band`` empty unless `with_mad` and `band` is
    given). See :func:`stages.depth._statistics._local_stats` for the definitions.
    """
    h, w = valid.shape
    radius = window // 2
    n = window * window
    lanes = max(8, min(64, (8192 // n) // 8 * 8))
    # Invalid pixels and the outside of the crop hold +inf, which sorts
    # after every valid value; extra columns on the right let the last
    # batch of a row read a full batch.
    padded = np.full((h + 2 * radius, w + 2 * radius + lanes), np.inf, dtype=np.float32)
    padded[radius : radius + h, radius : radius + w][valid] = values[valid]
    row_start = np.zeros(h + 1, dtype=np.int64)
    np.cumsum(np.count_nonzero(valid, axis=1), out=row_start[1:])
    total = int(row_start[-1])
    median = np.empty(total, dtype=np.float32)
    mad = np.empty(total if with_mad else 0, dtype=np.float32)
    count = np.empty(total, dtype=np.intp)
    in_band = np.empty(total if with_mad and band is not None else 0, dtype=np.intp)
    first, second = _sorting_network(n)
    with numba.parallel_chunksize(_ROWS_PER_TASK):
        _window_stats(
            padded,
            valid,
            window,
            lanes,
            first,
            second,
            _F32(-1.0 if band is None else band),
            row_start,
            median,
            mad,
            count,
            in_band,
        )
    return median, mad, count, in_band


@_jit
def _spread_falls(s, lane, med, h, last):
    """Run starts j in [0, last] whose left deviation still exceeds the right.

    The test holds on a prefix of the run starts; the search halves a
    window of fixed length with a select rather than a branch (the test is
    data dependent, so a branch would mispredict half the time).
    """
    base = 0
    length = last + 1
    while length > 1:
        half = length >> 1
        j = base + half
        base = j if s[j + h - 1, lane] - med < med - s[j, lane] else base
        length -= half
    return base + (1 if s[base + h - 1, lane] - med < med - s[base, lane] else 0)


@_jit
def _median_mad(s, lane, c):
    """Median and MAD of the sorted ``s[:c, lane]``, numpy's even-count rule.

    The h = ceil(c / 2) values nearest the median are a run of consecutive
    sorted values; the MAD's lower middle rank is the smallest largest
    deviation over such runs, found where the run's right deviation
    overtakes its left one; an even count also averages in the nearest
    value just outside that run.
    """
    half = _F32(0.5)
    med = half * (s[(c - 1) // 2, lane] + s[c // 2, lane])
    h = (c + 1) // 2
    last = c - h
    cross = _spread_falls(s, lane, med, h, last)
    before = max(cross - 1, 0)
    after = min(cross, last)
    spread_before = max(med - s[before, lane], s[before + h - 1, lane] - med)
    spread_after = max(med - s[after, lane], s[after + h - 1, lane] - med)
    if spread_before <= spread_after:
        run, mad = before, spread_before
    else:
        run, mad = after, spread_after
    if c % 2 == 0:
        outside = np.inf
        if run > 0:
            outside = med - s[run - 1, lane]
        if run + h < c:
            outside = min(outside, s[run + h, lane] - med)
        mad = half * (mad + _F32(outside))
    return med, mad


@_jit_parallel
def _window_stats(padded, valid, window, lanes, first, second, band, row_start, median, mad, count, in_band):
    """Kernel of :func:`window_stats`; ``band < 0`` means no band count.

    Each row's pixels are taken ``lanes`` at a time, from its first valid
    pixel to its last: entry e = (dy, dx) of the batch's windows is a
    contiguous run of ``padded`` (one row copy), and the sorting network
    then runs on all lanes at once, each comparator a vectorised min/max
    of two rows. Rows are independent and shared out between threads.
    """
    h, w = valid.shape
    n = window * window
    with_mad = mad.size > 0
    with_band = in_band.size > 0
    half = _F32(0.5)
    for y in prange(h):
        rank = row_start[y]
        if row_start[y + 1] == rank:
            continue
        start = 0
        while not valid[y, start]:
            start += 1
        stop = w
        while not valid[y, stop - 1]:
            stop -= 1
        batch = np.empty((n, lanes), dtype=np.float32)
        sizes = np.empty(lanes, dtype=np.int64)
        medians = np.empty(lanes, dtype=np.float32)
        spreads = np.empty(lanes, dtype=np.float32)
        limits = np.empty(lanes, dtype=np.float32)
        inside = np.empty(lanes, dtype=np.int64)
        for x0 in range(start, stop, lanes):
            # A row's last batch is cut down to its pixels (whole vectors).
            active = min(lanes, (stop - x0 + 7) // 8 * 8)
            sizes[:active] = 0
            # Unsigned indices spare numba's negative-index handling, which
            # would keep these loops from vectorising well.
            for e in range(n):
                src_y = np.uint64(y + e // window)
                src_x = np.uint64(x0 + e % window)
                ue = np.uint64(e)
                for lane in range(active):
                    v = padded[src_y, src_x + np.uint64(lane)]
                    batch[ue, np.uint64(lane)] = v
                    sizes[lane] += v < np.inf
            for c in range(first.size):
                i = np.uint64(first[c])
                j = np.uint64(second[c])
                for lane in range(active):
                    u = np.uint64(lane)
                    a = batch[i, u]
                    b = batch[j, u]
                    swap = b < a
                    batch[i, u] = b if swap else a
                    batch[j, u] = a if swap else b
            used = min(active, stop - x0)
            for lane in range(used):
                if not valid[y, x0 + lane]:
                    limits[lane] = -1.0  # counts nothing
                    continue
                size = sizes[lane]
                if with_mad:
                    medians[lane], spreads[lane] = _median_mad(batch, lane, size)
                    limits[lane] = band * spreads[lane]
                else:
                    medians[lane] = half * (batch[(size - 1) // 2, lane] + batch[size // 2, lane])
            if with_band:
                # |Z_j - median| <= limit needs no order: count it over the
                # window's entries, all lanes at once.
                inside[:used] = 0
                for e in range(n):
                    ue = np.uint64(e)
                    for lane in range(used):
                        d = batch[ue, np.uint64(lane)] - medians[lane]
                        inside[lane] += (d <= limits[lane]) & (-d <= limits[lane])
            for lane in range(used):
                if valid[y, x0 + lane]:
                    count[rank] = sizes[lane]
                    median[rank] = medians[lane]
                    if with_mad:
                        mad[rank] = spreads[lane]
                    if with_band:
                        in_band[rank] = inside[lane]
                    rank += 1


# ------------------------------------------------------ bilateral sums


def bilateral_sums(unit, first, last, dys, dxs, spatial, block, numerator, denominator):
    """See `_bilateral_sums`; blocks are shared out between threads one at a time."""
    with numba.parallel_chunksize(1):
        _bilateral_sums(unit, first, last, dys, dxs, spatial, block, numerator, denominator)


@numba.njit(cache=True, nogil=True, parallel=True, fastmath=_FMA)
def _bilateral_sums(unit, first, last, dys, dxs, spatial, block, numerator, denominator):
    r"""Add :math:`\sum_j w (u_j - u_i)` and :math:`\sum_j w` into the outputs.

    ``unit`` (float32) holds depth over :math:`\sqrt 2 \sigma_d` at valid
    pixels and a huge stand-in elsewhere, so a pair with one invalid end
    gets weight exactly 0. Row y's valid pixels lie in columns
    ``first[y]..last[y]`` (empty when ``first > last``). Each offset
    ``(dys[o], dxs[o])``, with ``dys`` non-negative and non-decreasing (one
    of each symmetric pair), has spatial weight ``spatial[o]``; the pair's
    weight :math:`w = w_s e^{-(u_i - u_j)^2}` is added to both ends.

    Rows are processed in blocks of ``block`` rows, at least the largest
    ``dy``: a block writes only its own rows and those of the next block,
    so all even blocks run in parallel, then all odd ones. The order of
    the additions, hence the result, does not depend on the thread count.
    """
    h, w = unit.shape
    n_blocks = (h + block - 1) // block
    for phase in range(2):
        for pair in prange((n_blocks - phase + 1) // 2):
            b = 2 * pair + phase
            weight_row = np.empty(w, dtype=np.float32)
            moment_row = np.empty(w, dtype=np.float32)
            for y in range(b * block, min(h, (b + 1) * block)):
                a = first[y]
                z = last[y]
                if a > z:
                    continue
                uy = np.uint64(y)
                for o in range(dys.size):
                    y2 = y + dys[o]
                    if y2 >= h:
                        break
                    dx = dxs[o]
                    x0 = max(a, first[y2] - dx)
                    x1 = min(z, last[y2] - dx) + 1
                    s = spatial[o]
                    uy2 = np.uint64(y2)
                    # Weights first, then one pass per end: the two ends
                    # may share a row, and separate loops keep every loop
                    # free of dependences, hence vectorised. Unsigned
                    # indices spare numba's negative-index handling.
                    for x in range(x0, x1):
                        ux = np.uint64(x)
                        d = unit[uy2, np.uint64(x + dx)] - unit[uy, ux]
                        wgt = s * _exp_nonpositive(-(d * d))
                        weight_row[ux] = wgt
                        moment_row[ux] = wgt * d
                    for x in range(x0, x1):
                        ux = np.uint64(x)
                        numerator[uy, ux] += moment_row[ux]
                        denominator[uy, ux] += weight_row[ux]
                    for x in range(x0, x1):
                        ux = np.uint64(x)
                        numerator[uy2, np.uint64(x + dx)] -= moment_row[ux]
                        denominator[uy2, np.uint64(x + dx)] += weight_row[ux]


# ------------------------------------------------------- Lee thinning


@_jit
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


@_jit
def _set_border(borders, lo, hi, row_words, slot, c):
    """Flag column c in ``slot`` (= direction * height + row)."""
    k = c >> 6
    borders[slot * row_words + k] |= np.uint64(1) << np.uint64(c & 63)
    lo[slot] = min(lo[slot], k)
    hi[slot] = max(hi[slot], k + 1)


@_jit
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


@_jit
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


@_jit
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


# ------------------------------------------------------ lattice value noise

_U32 = np.uint64(0xFFFFFFFF)


@_jit_parallel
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
