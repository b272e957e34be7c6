"""Per-branch depth denoising: the statistical (V5) and robust (V6) pipelines.

Every depth function works on one branch's bounding-box crop: ``depth`` is a
2-D float array in millimetres with NaN where depth is invalid, ``mask`` a
bool array of the same shape marking the branch's pixels. Statistics and
windows use only *valid* pixels: in the mask and finite. Each function
returns a new float32 array; pixels that are not valid come back unchanged,
bit for bit, so NaN stays NaN and nothing outside the mask is touched or
read. An empty mask, or one without valid depth, returns the input as
float32. Where a statistic is degenerate (a zero MAD or standard deviation,
a window with no other valid pixel) the affected pixels are left unchanged
rather than divided by zero.

V5 [Lin26]_: :func:`iqr_outliers`, :func:`zscore_outliers`,
:func:`local_outliers`, :func:`median_smooth`.
V6 [Lin26]_: :func:`mad_global`, :func:`spatial_consensus`, :func:`local_mad`,
:func:`guided_filter` (with :func:`guidance_image`),
:func:`adaptive_bilateral` (with :func:`branch_sigma_d`).

Local medians and MADs of every stage come from one exact kernel,
:func:`_local_stats`. It, the guided filter and the bilateral sums are
compiled with numba (:mod:`stages._kernels`, imported on first use), work
only on each row's span of valid pixels and run on numba's threads; their
results do not depend on the number of threads.

References
----------
.. [Lin26] Y. Lin, B. Xue, M. Zhang, S. Schofield and R. Green, "Progressive
   Per-Branch Depth Optimization for DEFOM-Stereo and SAM3 Joint Analysis in
   UAV Forestry Applications", Sections "Version 5" and "Version 6".
.. [Leys13] C. Leys, C. Ley, O. Klein, P. Bernard, L. Licata, "Detecting
   outliers: Do not use standard deviation around the mean, use absolute
   deviation around the median", J. Exp. Soc. Psychol. 49(4), 2013.
.. [IH93] B. Iglewicz, D. C. Hoaglin, "How to Detect and Handle Outliers",
   ASQC Quality Press, 1993.
.. [He13] K. He, J. Sun, X. Tang, "Guided Image Filtering", IEEE TPAMI
   35(6), 2013.
.. [TM98] C. Tomasi, R. Manduchi, "Bilateral Filtering for Gray and Color
   Images", ICCV 1998.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from functools import lru_cache
from typing import Literal, NamedTuple

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from stages._validate import check_int, check_real

__all__ = [
    "adaptive_bilateral",
    "branch_sigma_d",
    "guidance_image",
    "guided_filter",
    "iqr_outliers",
    "local_mad",
    "local_outliers",
    "mad_global",
    "median_smooth",
    "spatial_consensus",
    "zscore_outliers",
]

FloatImage = NDArray[np.float32]
BoolImage = NDArray[np.bool_]

# sigma = 1.4826 * MAD for normal data; 0.6745 is its reciprocal (paper's Eqs.).
_MAD_TO_SIGMA = 1.4826
# ITU-R BT.601 luma weights of R, G, B (OpenCV's RGB2GRAY).
_LUMA = (0.299, 0.587, 0.114)
_MODIFIED_Z = 0.6745
# Stand-in value of invalid pixels in the bilateral filter: its distance to
# any valid (normalised) depth is so large that exp(-d^2) underflows to
# exactly 0, while d^2 ~ 1e36 still fits in float32.
_FAR = np.float32(1e18)
# Rows per block of the bilateral kernel (at least its radius) and of the
# guided filter: blocks are the unit of parallel work, and their size fixes
# the order of additions, so results do not depend on the thread count.
_BILATERAL_BLOCK = 16


# --------------------------------------------------------------- validation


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
        raise ValueError(
            f"mask must have the shape of depth {depth.shape}, got {mask.shape}"
        )
    out = depth.astype(np.float32, copy=True)
    return out, mask & np.isfinite(out)


# ------------------------------------------------------- global statistics


def _sorted_median_mad(ordered: NDArray[np.float64]) -> tuple[float, float]:
    """Median and median absolute deviation (Eq. mad) of a sorted 1-D array.

    Both equal ``numpy.median`` of the values and of their absolute
    deviations, without sorting again: the h = ceil(n / 2) values nearest
    the median are a run of consecutive sorted values, and the MAD's lower
    middle rank is the largest deviation in the run where the right end's
    deviation overtakes the left end's (see ``stages._kernels._median_mad``,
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


def _replace_rounds(
    depth: ArrayLike, mask: ArrayLike, detect: _Detector, max_rounds: int
) -> FloatImage:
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


def iqr_outliers(
    depth: ArrayLike, mask: ArrayLike, *, alpha: float = 1.5, max_rounds: int = 3
) -> FloatImage:
    r"""V5 phase 1: multi-round interquartile-range outlier removal.

    Parameters
    ----------
    depth : (M, N) ndarray of float
        Branch crop of depth in mm, NaN where invalid.
    mask : (M, N) ndarray of bool
        The branch's pixels.
    alpha : float, optional
        Fence multiplier :math:`\alpha` (> 0).
    max_rounds : int, optional
        Maximum number of rounds :math:`T` (>= 1).

    Returns
    -------
    (M, N) ndarray of float32
        Depth with outliers replaced by the branch median.

    Notes
    -----
    Over the branch's valid depths, Eq. (iqr) of [Lin26]_ flags

    .. math:: Z_i < Q_1 - \alpha\,\mathrm{IQR} \;\lor\; Z_i > Q_3 + \alpha\,\mathrm{IQR},
              \qquad \mathrm{IQR} = Q_3 - Q_1

    and replaces flagged pixels with the branch median :math:`\tilde Z`.
    Quartiles use linear interpolation (``numpy.percentile``'s default).
    Each round recomputes :math:`Q_1, Q_3, \tilde Z` on the values left by
    the previous one; rounds stop when nothing is flagged. An IQR of 0 is
    not degenerate here (the rule divides by nothing): values off the
    plateau are then replaced.
    """
    alpha = check_real(alpha, "alpha", low=0.0, low_open=True)
    max_rounds = check_int(max_rounds, "max_rounds", minimum=1)

    def detect(values: NDArray[np.float64]) -> tuple[NDArray[np.bool_], float]:
        q1, median, q3 = np.percentile(values, (25.0, 50.0, 75.0))
        fence = alpha * (q3 - q1)
        return (values < q1 - fence) | (values > q3 + fence), float(median)

    return _replace_rounds(depth, mask, detect, max_rounds)


def zscore_outliers(
    depth: ArrayLike,
    mask: ArrayLike,
    *,
    threshold: float = 2.0,
    replace: Literal["median", "mean"] = "median",
) -> FloatImage:
    r"""V5 phase 2: z-score outlier replacement.

    Parameters
    ----------
    depth : (M, N) ndarray of float
        Branch crop of depth in mm, NaN where invalid.
    mask : (M, N) ndarray of bool
        The branch's pixels.
    threshold : float, optional
        z-score above which a pixel is an outlier (> 0).
    replace : {"median", "mean"}, optional
        Value written into outliers. The paper does not say; the default is
        the branch median because the mean is pulled towards the very
        outliers being replaced, while the median is not (50% breakdown).

    Returns
    -------
    (M, N) ndarray of float32
        Depth with outliers replaced.

    Notes
    -----
    Eq. (zscore) of [Lin26]_, one pass over the branch's valid depths:

    .. math:: z_i = \frac{|Z_i - \bar Z|}{\sigma}, \qquad \text{outlier if } z_i > 2,

    with the population standard deviation (ddof = 0). If
    :math:`\sigma = 0` the branch is returned unchanged.
    """
    threshold = check_real(threshold, "threshold", low=0.0, low_open=True)
    if replace not in ("median", "mean"):
        raise ValueError(f"replace must be 'median' or 'mean', got {replace!r}")

    def detect(values: NDArray[np.float64]) -> tuple[NDArray[np.bool_], float]:
        mean = float(values.mean())
        spread = threshold * float(values.std())
        if not spread > 0:
            return np.zeros(values.shape, dtype=bool), mean
        value = float(np.median(values)) if replace == "median" else mean
        return np.abs(values - mean) > spread, value

    return _replace_rounds(depth, mask, detect, 1)


def mad_global(
    depth: ArrayLike, mask: ArrayLike, *, tau_mad: float = 3.5, max_rounds: int = 3
) -> FloatImage:
    r"""V6 stage 1: multi-round global MAD outlier removal.

    Parameters
    ----------
    depth : (M, N) ndarray of float
        Branch crop of depth in mm, NaN where invalid.
    mask : (M, N) ndarray of bool
        The branch's pixels.
    tau_mad : float, optional
        Modified z-score threshold :math:`\tau_\mathrm{MAD}` (> 0).
    max_rounds : int, optional
        Maximum number of rounds :math:`T` (>= 1).

    Returns
    -------
    (M, N) ndarray of float32
        Depth with outliers replaced by the branch median.

    Notes
    -----
    Eqs. (mad) and (modified_z) of [Lin26]_ ([Leys13]_, [IH93]_):

    .. math:: \mathrm{MAD} = \operatorname{median}|Z_i - \tilde Z|, \qquad
              m_i = \frac{0.6745\,|Z_i - \tilde Z|}{\mathrm{MAD}},

    pixels with :math:`m_i > \tau_\mathrm{MAD}` get :math:`\tilde Z`;
    statistics are recomputed each round until nothing is flagged. A round
    that finds MAD = 0 (more than half the pixels share one value) stops
    and leaves the remaining pixels unchanged.
    """
    tau_mad = check_real(tau_mad, "tau_mad", low=0.0, low_open=True)
    max_rounds = check_int(max_rounds, "max_rounds", minimum=1)
    out, valid = _prepare(depth, mask)
    if not valid.any():
        return out
    values = out[valid].astype(np.float64)
    # The statistics come from a sorted copy kept up to date: a round's
    # outliers are a prefix and a suffix of the sorted values (|Z - median|
    # is monotone on either side), and their replacements are one block of
    # median values at the median's place.
    ordered = np.sort(values)
    for _ in range(max_rounds):
        median, mad = _sorted_median_mad(ordered)
        if not mad > 0:
            break
        limit = tau_mad * mad
        flagged = _MODIFIED_Z * np.abs(values - median) > limit
        if not flagged.any():
            break
        values[flagged] = median
        kept = ordered[~(_MODIFIED_Z * np.abs(ordered - median) > limit)]
        at = int(np.searchsorted(kept, median))
        ordered = np.concatenate(
            (kept[:at], np.full(ordered.size - kept.size, median), kept[at:])
        )
    out[valid] = values
    return out


# ------------------------------------------------- local-statistics kernel


class _LocalStats(NamedTuple):
    """Window statistics at the valid pixels, in row-major (``nonzero``) order."""

    median: NDArray[np.float32]
    mad: NDArray[np.float32] | None
    count: NDArray[np.intp]
    in_band: NDArray[np.intp] | None


def _local_stats(
    values: FloatImage,
    valid: BoolImage,
    window: int,
    *,
    with_mad: bool = True,
    band: float | None = None,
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

    The compiled kernel (:func:`stages._kernels.window_stats`) sorts every
    window with a sorting network, many pixels of a row at once (one per
    SIMD lane), invalid entries sorting last as +inf; the median is then
    read off directly, the MAD comes from a binary search on the sorted
    window and the band count from one comparison per entry. Rows run in
    parallel.
    """
    from stages import _kernels  # here: numba is slow to import

    median, mad, count, in_band = _kernels.window_stats(
        values, valid, window, with_mad=with_mad, band=band
    )
    return _LocalStats(
        median,
        mad if with_mad else None,
        count,
        in_band if with_mad and band is not None else None,
    )


def _box_sum(image: NDArray[np.float64], window: int) -> NDArray[np.float64]:
    """Sum over each pixel's ``window`` x ``window`` square, zero outside."""
    return cv2.boxFilter(
        image, -1, (window, window), normalize=False, borderType=cv2.BORDER_CONSTANT
    )


# ----------------------------------------------------------- local filters


def local_outliers(
    depth: ArrayLike, mask: ArrayLike, *, window: int = 7, beta: float = 2.0
) -> FloatImage:
    r"""V5 phase 3: local spatial outliers against the local median.

    Parameters
    ----------
    depth : (M, N) ndarray of float
        Branch crop of depth in mm, NaN where invalid.
    mask : (M, N) ndarray of bool
        The branch's pixels.
    window : int, optional
        Odd side of the square window (>= 1).
    beta : float, optional
        Multiplier :math:`\beta` of the local standard deviation (> 0).

    Returns
    -------
    (M, N) ndarray of float32
        Depth with local outliers replaced by their local median.

    Notes
    -----
    Eq. (local_outlier) of [Lin26]_:

    .. math:: |Z_i - \tilde Z_i^\mathrm{loc}| > \beta\,\sigma_i^\mathrm{loc}.

    :math:`\sigma^\mathrm{loc}` is the population standard deviation from
    normalised box filters (sums of :math:`Z` and :math:`Z^2` over the
    window's valid pixels divided by their count, centre included);
    :math:`\tilde Z^\mathrm{loc}` is the exact median of the same pixels.
    Statistics come from the input, so replacements do not cascade. The
    test divides by nothing; a window with :math:`\sigma^\mathrm{loc} = 0`
    holds one value, which is its median, so it is left unchanged.
    """
    window = check_int(window, "window", minimum=1, odd=True)
    beta = check_real(beta, "beta", low=0.0, low_open=True)
    out, valid = _prepare(depth, mask)
    if not valid.any():
        return out
    values = out[valid]
    # Centring on the branch median keeps E[Z^2] - E[Z]^2 well conditioned.
    centred = np.where(valid, out.astype(np.float64) - float(np.median(values)), 0.0)
    count = _box_sum(valid.astype(np.float64), window)[valid]
    mean = _box_sum(centred, window)[valid] / count
    mean_sq = _box_sum(centred * centred, window)[valid] / count
    sigma = np.sqrt(np.maximum(mean_sq - mean * mean, 0.0))
    median = _local_stats(out, valid, window, with_mad=False).median
    flagged = np.abs(values - median) > beta * sigma
    values[flagged] = median[flagged]
    out[valid] = values
    return out


def median_smooth(depth: ArrayLike, mask: ArrayLike, *, window: int = 5) -> FloatImage:
    r"""V5 phase 4: median filter restricted to the branch.

    Parameters
    ----------
    depth : (M, N) ndarray of float
        Branch crop of depth in mm, NaN where invalid.
    mask : (M, N) ndarray of bool
        The branch's pixels.
    window : int, optional
        Odd side of the square window (>= 1).

    Returns
    -------
    (M, N) ndarray of float32
        Every valid pixel replaced by the exact median of the valid pixels
        in its window (centre included; even counts average the two middle
        values).
    """
    window = check_int(window, "window", minimum=1, odd=True)
    out, valid = _prepare(depth, mask)
    if valid.any():
        out[valid] = _local_stats(out, valid, window, with_mad=False).median
    return out


def spatial_consensus(
    depth: ArrayLike,
    mask: ArrayLike,
    *,
    window: int = 11,
    gamma: float = 2.0,
    min_consensus: float = 0.3,
    consensus: Literal["density", "window", "neighbours"] = "density",
) -> FloatImage:
    r"""V6 stage 2: spatial density consensus.

    Parameters
    ----------
    depth : (M, N) ndarray of float
        Branch crop of depth in mm, NaN where invalid.
    mask : (M, N) ndarray of bool
        The branch's pixels.
    window : int, optional
        Odd side of the square window (>= 1).
    gamma : float, optional
        Consistency multiplier :math:`\gamma` (> 0).
    min_consensus : float, optional
        Consensus ratio :math:`\rho` needed to call an inconsistent pixel
        an isolated outlier, in [0, 1].
    consensus : {"density", "window", "neighbours"}, optional
        Which neighbours count towards :math:`\rho_i` (see Notes).

    Returns
    -------
    (M, N) ndarray of float32
        Depth with isolated outliers replaced by their local median.

    Notes
    -----
    Eqs. (local_sigma) and (consistent) of [Lin26]_: over the valid pixels of
    the window centred on :math:`i`, :math:`\tilde Z_i^\mathrm{loc}` is the
    median and :math:`\hat\sigma_i = 1.4826\,\mathrm{MAD}_i^\mathrm{loc}`;
    :math:`i` is consistent if
    :math:`|Z_i - \tilde Z_i^\mathrm{loc}| \le \gamma\,\hat\sigma_i`. The
    paper then calls :math:`i` "an isolated outlier if it is itself
    inconsistent, yet its neighborhood has high consensus
    (:math:`\rho_i \ge 0.3`)", :math:`\rho_i` being "the fraction of
    neighbors satisfying Eq. (consistent)". That sentence is read in one of
    three ways:

    * ``"density"`` (default): :math:`\rho_i` is the density of the
      neighbours :math:`j \ne i` that satisfy Eq. (consistent) in
      :math:`i`'s window *and* disagree with :math:`i`,

      .. math:: \rho_i = \frac{|\{j : |Z_j - \tilde Z_i^\mathrm{loc}| \le \gamma\hat\sigma_i,\;
                |Z_j - Z_i| > \gamma\hat\sigma_i\}|}{|\{j\}|}

      the neighbourhood's consensus against :math:`i`'s own depth. A lone
      flying pixel, or one of a small cluster, has nearly every neighbour
      against it; a pixel only just outside the band still shares its
      depth with many neighbours and is kept unless :math:`\rho` is low.
      Both :math:`\gamma` and :math:`\rho` change the result.
    * ``"window"``: :math:`\rho_i` counts the neighbours with
      :math:`|Z_j - \tilde Z_i^\mathrm{loc}| \le \gamma\,\hat\sigma_i`
      alone. At least half of a window lies within one MAD of its median,
      so for :math:`\gamma \ge 0.675` this :math:`\rho_i \ge 0.5` always
      and the paper's :math:`\rho \ge 0.3` never decides anything: the
      stage is then a local MAD test at :math:`\gamma`.
    * ``"neighbours"``: :math:`\rho_i` is the fraction of those
      neighbours that are consistent with *their own* windows (nearly all
      are, on a smooth branch).

    :math:`i` is replaced by :math:`\tilde Z_i^\mathrm{loc}` if it is
    inconsistent while :math:`\rho_i \ge` ``min_consensus``. Pixels whose
    local MAD is 0, or with no valid neighbour, are left unchanged. A real
    depth step survives because near it each side still holds the window
    median and spread of its own plane.
    """
    window = check_int(window, "window", minimum=1, odd=True)
    gamma = check_real(gamma, "gamma", low=0.0, low_open=True)
    min_consensus = check_real(min_consensus, "min_consensus", low=0.0)
    if min_consensus > 1:
        raise ValueError(f"min_consensus must be <= 1, got {min_consensus!r}")
    if consensus not in ("density", "window", "neighbours"):
        raise ValueError(f"consensus must be 'density', 'window' or 'neighbours', got {consensus!r}")
    out, valid = _prepare(depth, mask)
    if not valid.any():
        return out
    band = gamma * _MAD_TO_SIGMA
    stats = _local_stats(out, valid, window, band=band if consensus == "window" else None)
    assert stats.mad is not None
    values = out[valid]
    tolerance = np.float32(band) * stats.mad
    consistent = np.abs(values - stats.median) <= tolerance
    # A positive MAD implies two distinct values, so neighbours >= 1. Only
    # inconsistent centres can be flagged, and those never count themselves
    # among the agreeing pixels of their window.
    neighbours = stats.count - 1
    candidates = ~consistent & (stats.mad > 0)
    if consensus == "density":
        agreeing = np.zeros(values.shape, dtype=np.intp)
        agreeing[candidates] = _against(out, valid, window, candidates, stats.median[candidates], tolerance[candidates])
    elif consensus == "window":
        assert stats.in_band is not None
        agreeing = stats.in_band
    else:
        consistent_image = np.zeros(out.shape, dtype=np.float64)
        consistent_image[valid] = consistent
        agreeing = np.rint(_box_sum(consistent_image, window)[valid]).astype(np.intp)
    flagged = candidates & (agreeing >= min_consensus * neighbours)
    values[flagged] = stats.median[flagged]
    out[valid] = values
    return out


# Window values gathered at once by _against: 4 M float32, 16 MB.
_GATHER_VALUES = 1 << 22


def _against(
    out: FloatImage, valid: BoolImage, window: int, chosen: BoolImage, median: np.ndarray, tolerance: np.ndarray
) -> np.ndarray:
    """For the ``chosen`` valid pixels (in ``out[valid]`` order): how many of their window's valid neighbours are
    within ``tolerance`` of the window ``median`` and further than ``tolerance`` from the pixel itself.

    Only the inconsistent pixels, a few percent of a branch, are gathered,
    as (n, window, window) blocks of their windows, a bounded number at a
    time so that a branch of nothing but outliers cannot exhaust memory.
    """
    radius = window // 2
    padded = np.pad(np.where(valid, out, np.float32(np.nan)), radius, constant_values=np.nan)
    windows = np.lib.stride_tricks.sliding_window_view(padded, (window, window))
    rows, cols = np.nonzero(valid)
    rows, cols = rows[chosen], cols[chosen]
    counts = np.empty(rows.size, dtype=np.intp)
    step = max(1, _GATHER_VALUES // (window * window))
    for start in range(0, rows.size, step):
        part = slice(start, start + step)
        patches = windows[rows[part], cols[part]]
        centre = out[rows[part], cols[part]][:, None, None]
        band = tolerance[part, None, None]
        with np.errstate(invalid="ignore"):  # NaN (invalid) neighbours compare False
            against = (np.abs(patches - median[part, None, None]) <= band) & (np.abs(patches - centre) > band)
        counts[part] = against.sum(axis=(1, 2))
    return counts


def local_mad(
    depth: ArrayLike, mask: ArrayLike, *, window: int = 7, tau_l: float = 3.0
) -> FloatImage:
    r"""V6 stage 3: local MAD outlier replacement.

    Parameters
    ----------
    depth : (M, N) ndarray of float
        Branch crop of depth in mm, NaN where invalid.
    mask : (M, N) ndarray of bool
        The branch's pixels.
    window : int, optional
        Odd side of the square window (>= 1).
    tau_l : float, optional
        Threshold :math:`\tau_L` in robust standard deviations (> 0).

    Returns
    -------
    (M, N) ndarray of float32
        Depth with local outliers replaced by their local median.

    Notes
    -----
    Eq. (local_mad) of [Lin26]_, statistics over the window's valid pixels
    (centre included):

    .. math:: |Z_i - \tilde Z_i^\mathrm{loc}| > \tau_L \cdot 1.4826 \cdot
              \mathrm{MAD}_i^\mathrm{loc}.

    Pixels whose local MAD is 0 are left unchanged.
    """
    window = check_int(window, "window", minimum=1, odd=True)
    tau_l = check_real(tau_l, "tau_l", low=0.0, low_open=True)
    out, valid = _prepare(depth, mask)
    if not valid.any():
        return out
    stats = _local_stats(out, valid, window)
    assert stats.mad is not None
    values = out[valid]
    limit = np.float32(tau_l * _MAD_TO_SIGMA) * stats.mad
    flagged = (stats.mad > 0) & (np.abs(values - stats.median) > limit)
    values[flagged] = stats.median[flagged]
    out[valid] = values
    return out


# ----------------------------------------------------------- guided filter


def guidance_image(
    image: ArrayLike, *, weights: Sequence[float] = (0.4, 0.3, 0.15, 0.15)
) -> FloatImage:
    r"""Multi-channel guidance for :func:`guided_filter` (V6 stage 4).

    Parameters
    ----------
    image : (H, W, 3) ndarray of uint8
        RGB image.
    weights : sequence of 4 float, optional
        Weights of grayscale, CIELAB L, a and b; non-negative with a
        positive sum.

    Returns
    -------
    (H, W) ndarray of float32
        Guidance in [0, 1].

    Notes
    -----
    [Lin26]_ combines grayscale intensity and CIELAB L, a, b with weights
    [0.4, 0.3, 0.15, 0.15]. Each channel is first brought to [0, 1]
    (gray/255, L/100, (a+128)/255, (b+128)/255) and the weights are divided
    by their sum, so the guidance is always in [0, 1]: the guided filter's
    :math:`\epsilon = 0.01` is only meaningful relative to such a guidance,
    as in [He13]_. Gray is ITU-R BT.601 luma; Lab is OpenCV's sRGB (D65)
    conversion.
    """
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(
            f"image must be an (H, W, 3) uint8 RGB array, got shape {image.shape} "
            f"and dtype {image.dtype}"
        )
    try:
        w = np.asarray(weights, dtype=np.float64)
    except (TypeError, ValueError):
        w = np.full(1, np.nan)
    if w.shape != (4,) or not np.all(np.isfinite(w)) or np.any(w < 0) or not w.sum() > 0:
        raise ValueError(
            f"weights must be 4 finite non-negative numbers with a positive sum, "
            f"got {weights!r}"
        )
    rgb = image.astype(np.float32) / np.float32(255)
    lab = cv2.cvtColor(rgb, cv2.COLOR_RGB2Lab)
    w = w / w.sum()
    # Both terms are affine maps of a 3-channel image, one pass each: the
    # luma weights of RGB2GRAY, and the Lab channels' scalings and offsets.
    gray_term = cv2.transform(rgb, (w[0] * np.array([_LUMA])).astype(np.float32))
    lab_term = cv2.transform(
        lab,
        np.array(
            [[w[1] / 100, w[2] / 255, w[3] / 255, (w[2] + w[3]) * 128 / 255]], dtype=np.float32
        ),
    )
    return cv2.add(gray_term, lab_term)


def guided_filter(
    depth: ArrayLike,
    mask: ArrayLike,
    guidance: ArrayLike,
    *,
    radius: int = 4,
    eps: float = 0.01,
) -> FloatImage:
    r"""V6 stage 4: guided filter restricted to the branch.

    Parameters
    ----------
    depth : (M, N) ndarray of float
        Branch crop of depth in mm, NaN where invalid.
    mask : (M, N) ndarray of bool
        The branch's pixels.
    guidance : (M, N) ndarray of float
        Guidance crop, normally from :func:`guidance_image` (in [0, 1]).
    radius : int, optional
        Window radius :math:`r` (>= 1); windows are (2r+1) x (2r+1).
    eps : float, optional
        Regularisation :math:`\epsilon` (>= 0), in squared guidance units.

    Returns
    -------
    (M, N) ndarray of float32
        Filtered depth.

    Notes
    -----
    Eqs. (guided_filter) and (guided_coeff) of [Lin26]_, after [He13]_:

    .. math:: a_k = \frac{\overline{Ip}_k - \bar I_k \bar p_k}{\sigma_k^2 + \epsilon},
              \quad b_k = \bar p_k - a_k \bar I_k, \quad
              q_i = \bar a_i I_i + \bar b_i.

    Every mean is a masked box mean: over the valid pixels of the window
    only (normalised convolution), and :math:`\bar a_i, \bar b_i` average
    the coefficients of the windows centred on valid pixels; the window
    sums are OpenCV box filters (float64), so no kernel needs compiling. Depth is
    centred on the branch median for conditioning (the filter is
    shift-equivariant). With ``eps = 0`` a window of flat guidance
    (:math:`\sigma_k^2 = 0`, hence zero covariance) takes :math:`a_k = 0`,
    the :math:`\epsilon \to 0^+` limit.
    """
    radius = check_int(radius, "radius", minimum=1)
    eps = check_real(eps, "eps", low=0.0)
    out, valid = _prepare(depth, mask)
    guide = np.asarray(guidance, dtype=np.float64)
    if guide.shape != out.shape:
        raise ValueError(
            f"guidance must have the shape of depth {out.shape}, got {guide.shape}"
        )
    if not np.all(np.isfinite(guide[valid])):
        raise ValueError("guidance must be finite on the branch's valid pixels")
    if not valid.any():
        return out
    values = out[valid]
    shift = np.float64(np.median(values))
    weight = valid.astype(np.float64)
    p = np.where(valid, out.astype(np.float64) - shift, 0.0)
    i = np.where(valid, guide, 0.0)

    def window_sum(image: np.ndarray) -> np.ndarray:
        # the window clipped to the crop: zeros beyond it add nothing
        side = 2 * radius + 1
        return cv2.boxFilter(image, cv2.CV_64F, (side, side), normalize=False, borderType=cv2.BORDER_CONSTANT)

    n = np.maximum(window_sum(weight), 1.0)  # >= 1 at every valid pixel: it counts itself
    mean_i, mean_p = window_sum(i) / n, window_sum(p) / n
    covariance = window_sum(i * p) / n - mean_i * mean_p
    variance = np.maximum(window_sum(i * i) / n - mean_i * mean_i, 0.0)
    denominator = variance + eps
    a = np.divide(covariance, denominator, out=np.zeros_like(covariance), where=denominator > 0) * weight
    b = (mean_p - a * mean_i) * weight
    filtered = window_sum(a) / n * guide + window_sum(b) / n
    out[valid] = filtered[valid] + shift
    return out


# ------------------------------------------------------ adaptive bilateral


def branch_sigma_d(depth: ArrayLike, mask: ArrayLike, *, alpha_d: float = 1.5) -> float:
    r"""Depth-range bandwidth of :func:`adaptive_bilateral` for one branch.

    Parameters
    ----------
    depth : (M, N) ndarray of float
        Branch crop of depth in mm, NaN where invalid.
    mask : (M, N) ndarray of bool
        The branch's pixels.
    alpha_d : float, optional
        Multiplier :math:`\alpha_d` (> 0).

    Returns
    -------
    float
        :math:`\sigma_d = \alpha_d \cdot 1.4826 \cdot \mathrm{MAD}` in mm
        (Eq. adaptive_sigma of [Lin26]_) over the branch's valid depths; NaN
        if it has none.
    """
    alpha_d = check_real(alpha_d, "alpha_d", low=0.0, low_open=True)
    out, valid = _prepare(depth, mask)
    return _median_sigma_d(out[valid], alpha_d)[1]


def _median_sigma_d(values: NDArray[np.float32], alpha_d: float) -> tuple[float, float]:
    """The branch median and sigma_d of :func:`branch_sigma_d`; NaN for no values."""
    if values.size == 0:
        return math.nan, math.nan
    median, mad = _sorted_median_mad(np.sort(values.astype(np.float64)))
    return median, alpha_d * _MAD_TO_SIGMA * mad


def adaptive_bilateral(
    depth: ArrayLike,
    mask: ArrayLike,
    *,
    alpha_d: float = 1.5,
    sigma_s: float = 7.0,
    radius: int | None = None,
    footprint: Literal["disc", "square"] = "disc",
    sigma_d: float | None = None,
) -> FloatImage:
    r"""V6 stage 5: bilateral filter with a per-branch depth bandwidth.

    Parameters
    ----------
    depth : (M, N) ndarray of float
        Branch crop of depth in mm, NaN where invalid.
    mask : (M, N) ndarray of bool
        The branch's pixels.
    alpha_d : float, optional
        Multiplier :math:`\alpha_d` of the branch's robust sigma (> 0).
    sigma_s : float, optional
        Spatial bandwidth :math:`\sigma_s` in pixels (> 0).
    radius : int or None, optional
        Radius of the neighbourhood :math:`\mathcal N_i` in pixels (>= 1).
        The paper gives none; ``None`` uses :math:`\lceil 2\sigma_s \rceil`
        (14 px by default), where the spatial weight has fallen to
        :math:`e^{-2}`.
    footprint : {"disc", "square"}, optional
        Shape of :math:`\mathcal N_i`, which the paper does not give either:
        offsets with :math:`\|p_i - p_j\| \le r` (default; isotropic like
        the Gaussian, as in OpenCV's ``bilateralFilter``, and about 27%
        less work) or the full (2r+1) x (2r+1) square.
    sigma_d : float or None, optional
        The depth bandwidth in mm, when it comes from another depth of the
        branch (Eq. mad's :math:`\mathrm{MAD}_k` is that of the depth
        entering V6: :func:`branch_sigma_d` of it); None computes it from
        `depth` (then `alpha_d` applies).

    Returns
    -------
    (M, N) ndarray of float32
        Filtered depth.

    Notes
    -----
    Eqs. (bilateral) and (adaptive_sigma) of [Lin26]_, after [TM98]_:

    .. math:: q_i = \frac{\sum_j w_s(i,j)\,w_d(i,j)\,Z_j}{\sum_j w_s(i,j)\,w_d(i,j)},
              \quad w_s = e^{-\|p_i - p_j\|^2 / 2\sigma_s^2},
              \quad w_d = e^{-|Z_i - Z_j|^2 / 2\sigma_d^2},

    with :math:`\sigma_d` from :func:`branch_sigma_d` (of `depth`, unless
    given). The sums run over
    the valid pixels of the footprint, centre included, and are evaluated
    exactly (no range look-up table), as
    :math:`q_i = Z_i + \sum_j w (Z_j - Z_i) / \sum_j w` for float32
    accuracy. Each pair's weight is computed once and added to both of its
    pixels (:math:`w` is symmetric). If :math:`\sigma_d = 0` the branch is
    returned unchanged.
    """
    alpha_d = check_real(alpha_d, "alpha_d", low=0.0, low_open=True)
    sigma_s = check_real(sigma_s, "sigma_s", low=0.0, low_open=True)
    if radius is None:
        radius = math.ceil(2.0 * sigma_s)
    radius = check_int(radius, "radius", minimum=1)
    if footprint not in ("disc", "square"):
        raise ValueError(f"footprint must be 'disc' or 'square', got {footprint!r}")
    out, valid = _prepare(depth, mask)
    values = out[valid]
    median, own_sigma_d = _median_sigma_d(values, alpha_d)
    if sigma_d is None:
        sigma_d = own_sigma_d
    elif math.isinf(sigma_d) or sigma_d < 0:
        raise ValueError(f"sigma_d must be a finite number >= 0, got {sigma_d!r}")
    if not sigma_d > 0:
        return out
    scale = math.sqrt(2.0) * sigma_d
    unit = np.full(out.shape, _FAR, dtype=np.float32)
    unit[valid] = (values - np.float32(median)) / np.float32(scale)
    numerator, denominator = _bilateral_sums(
        unit, valid, radius, sigma_s, disc=footprint == "disc"
    )
    out[valid] = values + np.float32(scale) * (numerator[valid] / denominator[valid])
    return out


@lru_cache(maxsize=16)
def _footprint(
    radius: int, sigma_s: float, disc: bool
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float32]]:
    """One offset of each symmetric pair, by increasing dy, and its spatial weight."""
    dys, dxs = [], []
    for dy in range(radius + 1):
        for dx in range(-radius, radius + 1):
            if (dy == 0 and dx <= 0) or (disc and dy * dy + dx * dx > radius * radius):
                continue
            dys.append(dy)
            dxs.append(dx)
    dy_arr = np.array(dys, dtype=np.int64)
    dx_arr = np.array(dxs, dtype=np.int64)
    spatial = np.exp(-(dy_arr**2 + dx_arr**2) / (2.0 * sigma_s * sigma_s)).astype(np.float32)
    for a in (dy_arr, dx_arr, spatial):
        a.setflags(write=False)
    return dy_arr, dx_arr, spatial


def _bilateral_sums(
    unit: FloatImage, valid: BoolImage, radius: int, sigma_s: float, *, disc: bool
) -> tuple[FloatImage, FloatImage]:
    r"""Sums :math:`\sum_j w\,(u_j - u_i)` and :math:`\sum_j w` over the footprint.

    ``unit`` is depth divided by :math:`\sqrt 2\,\sigma_d`, so the range
    weight is :math:`e^{-(u_i - u_j)^2}`; invalid pixels hold ``_FAR``,
    which makes their weight to any valid pixel exactly 0. The compiled
    kernel (:func:`stages._kernels.bilateral_sums`) visits one offset of each
    symmetric pair, only between the first and last valid pixel of each row,
    and adds each pair's weight to both ends; the centre's own weight 1
    starts the denominator.
    """
    from stages import _kernels  # here: numba is slow to import

    numerator = np.zeros(unit.shape, dtype=np.float32)
    denominator = np.ones(unit.shape, dtype=np.float32)
    block = max(radius, _BILATERAL_BLOCK)
    _kernels.bilateral_sums(
        unit,
        *_row_spans(valid),
        *_footprint(radius, float(sigma_s), disc),
        block,
        numerator,
        denominator,
    )
    return numerator, denominator


def _row_spans(valid: BoolImage) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Columns of each row's first and last valid pixel; (W, -1) for an empty row."""
    width = valid.shape[1]
    has_valid = valid.any(axis=1)
    first = np.where(has_valid, np.argmax(valid, axis=1), width)
    last = np.where(has_valid, width - 1 - np.argmax(valid[:, ::-1], axis=1), -1)
    return first.astype(np.int64), last.astype(np.int64)
