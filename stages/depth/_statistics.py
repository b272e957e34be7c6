"""Robust statistics of a branch's depth, globally and in windows, that every denoising step uses.

Conventions of every depth function (``stages.depth``): it works on one
branch's bounding-box crop: ``depth`` is a 2-D float array in millimetres
with NaN where depth is invalid, ``mask`` a bool array of the same shape
marking the branch's pixels. Statistics and windows use only *valid*
pixels: in the mask and finite. Each function returns a new float32 array;
pixels that are not valid come back unchanged, bit for bit, so NaN stays
NaN and nothing outside the mask is touched or read. An empty mask, or one
without valid depth, returns the input as float32. Where a statistic is
degenerate (a zero MAD or standard deviation, a window with no other valid
pixel) the affected pixels are left unchanged rather than divided by zero.

Local medians and MADs of every step come from one exact kernel,
:func:`_local_stats`. It, the guided filter and the bilateral sums are
compiled with numba (:mod:`stages.depth._kernels`, imported on first use), work
only on each row's span of valid pixels and run on numba's threads; their
results do not depend on the number of threads.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["BoolImage", "FloatImage"]


FloatImage = NDArray[np.float32]


BoolImage = NDArray[np.bool_]


# sigma = 1.4826 * MAD for normal data; 0.6745 is its reciprocal (paper's Eqs.).
_MAD_TO_SIGMA = 1.4826


def _prepare(depth: ArrayLike, mask: ArrayLike) -> tuple[FloatImage, BoolImage]:
    """Validate a branch crop; return a float32 copy of it and its valid pixels."""
    depth = np.asarray(depth)
    mask = np.asarray(mask)
    if depth.ndim != 2:
        raise ValueError(f"depth must be a 2-D array, got shape {depth.shape}")
    if not np.issubdtype(depth.dtype, np.floating):
        raise ValueError(f"depth must be a floating-point array, got dtype {depth.dtype}")
    if mask.dtype != np.bool_:
        raise ValueError(f"mask must be a bool array, got dtype {mask.dtype}")
    if mask.shape != depth.shape:
        raise ValueError(f"mask must have the shape of depth {depth.shape}, got {mask.shape}")
    out = depth.astype(np.float32, copy=True)
    return out, mask & np.isfinite(out)


def _sorted_median_mad(ordered: NDArray[np.float64]) -> tuple[float, float]:
    """Median and median absolute deviation (Eq. mad) of a sorted 1-D array.

    Both equal ``numpy.median`` of the values and of their absolute
    deviations, without sorting again: the h = ceil(n / 2) values nearest
    the median are a run of consecutive sorted values, and the MAD's lower
    middle rank is the largest deviation in the run where the right end's
    deviation overtakes the left end's (see ``stages.depth._kernels._median_mad``,
    the same rule per window); an even count also averages in the nearest
    value outside that run.
    """
    n = ordered.size
    median = 0.5 * (ordered[(n - 1) // 2] + ordered[n // 2])
    h = (n + 1) // 2
    last = n - h
    left = median - ordered[: last + 1]  # deviation of each run's first value
    right = ordered[h - 1 :] - median  # ... and of its last value
    falls = right < left
    cross = last + 1 if falls.all() else int(np.argmin(falls))
    before, after = max(cross - 1, 0), min(cross, last)
    spread_before = max(left[before], right[before])
    spread_after = max(left[after], right[after])
    run, mad = (before, spread_before) if spread_before <= spread_after else (after, spread_after)
    if n % 2 == 0:
        outside = min(
            median - ordered[run - 1] if run > 0 else math.inf,
            ordered[run + h] - median if run + h < n else math.inf,
        )
        mad = 0.5 * (mad + outside)
    return float(median), float(mad)


_Detector = Callable[[NDArray[np.float64]], tuple[NDArray[np.bool_], float]]


def _replace_rounds(depth: ArrayLike, mask: ArrayLike, detect: _Detector, max_rounds: int) -> FloatImage:
    """Replace flagged valid pixels, recomputing the statistics each round.

    ``detect`` maps the current valid depths to (flags, replacement value);
    rounds stop early once it flags nothing.
    """
    out, valid = _prepare(depth, mask)
    if not valid.any():
        return out
    values = out[valid].astype(np.float64)
    for _ in range(max_rounds):
        flagged, replacement = detect(values)
        if not flagged.any():
            break
        values[flagged] = replacement
    out[valid] = values
    return out


class _LocalStats(NamedTuple):
    """Window statistics at the valid pixels, in row-major (``nonzero``) order."""

    median: NDArray[np.float32]
    mad: NDArray[np.float32] | None
    count: NDArray[np.intp]  # type: ignore[assignment]  # a field named as tuple.count, the window's count
    in_band: NDArray[np.intp] | None


def _local_stats(
    values: FloatImage,
    valid: BoolImage,
    window: int,
    *,
    with_mad: bool = True,
    band: float | None = None,
    device: str | None = None,
) -> _LocalStats:
    r"""Exact median, MAD and band count over each valid pixel's window.

    For every valid pixel :math:`i`, over the valid pixels :math:`j` of the
    ``window`` x ``window`` square centred on it (the centre included):
    :math:`\tilde Z_i = \operatorname{median} Z_j`,
    :math:`\mathrm{MAD}_i = \operatorname{median}|Z_j - \tilde Z_i|` and, if
    ``band`` is given, the number of :math:`j` with
    :math:`|Z_j - \tilde Z_i| \le \mathrm{band}\cdot\mathrm{MAD}_i`. An even
    number of entries takes the mean of the two middle ones, as
    ``numpy.median`` does; all arithmetic is float32.

    The compiled kernel (:func:`stages.depth._kernels.window_stats`) sorts every
    window with a sorting network, many pixels of a row at once (one per
    SIMD lane), invalid entries sorting last as +inf; the median is then
    read off directly, the MAD comes from a binary search on the sorted
    window and the band count from one comparison per entry. Rows run in
    parallel. With a torch ``device`` the same values come from torch
    there (:func:`stages.depth._torch.window_stats`, e.g. on the GPU the
    models use).
    """
    if device is not None:
        from stages.depth import _torch  # lazy, for start-up: torch

        median, mad, count, in_band = _torch.window_stats(values, valid, window, with_mad=with_mad, band=band, device=device)
    else:
        from stages.depth import _kernels  # lazy, for start-up: numba

        median, mad, count, in_band = _kernels.window_stats(values, valid, window, with_mad=with_mad, band=band)
    return _LocalStats(
        median,
        mad if with_mad else None,
        count,
        in_band if with_mad and band is not None else None,
    )


def _box_sum(image: NDArray[np.float64], window: int) -> NDArray[np.float64]:
    """Sum over each pixel's ``window`` x ``window`` square, zero outside."""
    return cv2.boxFilter(image, -1, (window, window), normalize=False, borderType=cv2.BORDER_CONSTANT)  # type: ignore[return-value]  # OpenCV's stubs lose the dtype
