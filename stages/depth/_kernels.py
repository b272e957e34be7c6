"""Compiled kernels of :mod:`stages.depth`: the window median and MAD of the
V6 filters, and the adaptive bilateral's weighted sums (set-up and the
kernels' contract: :mod:`stages._numba`).

References
----------
.. [Knu98] D. E. Knuth, *The Art of Computer Programming*, vol. 3, 2nd ed.,
   Addison-Wesley, 1998: section 5.3.4, networks for sorting (Batcher's
   merge exchange).
"""

from __future__ import annotations

import functools
import math

import numba
import numpy as np
from llvmlite import ir
from numba import prange, types
from numba.extending import intrinsic

from stages._numba import jit, jit_parallel
from stages.depth._windows import padded_for_windows

__all__ = ["bilateral_sums", "window_stats"]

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
    h = valid.shape[0]
    radius = window // 2
    n = window * window
    lanes = max(8, min(64, (8192 // n) // 8 * 8))
    # Invalid pixels and the outside of the crop hold +inf, which sorts
    # after every valid value; extra columns on the right let the last
    # batch of a row read a full batch.
    padded = padded_for_windows(values, valid, radius, right=lanes)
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


@jit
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


@jit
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


@jit_parallel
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
