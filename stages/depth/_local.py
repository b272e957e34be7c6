"""Window filters: V5's local outliers and median smoothing, V6's spatial density consensus and
local MAD [Lin26]_.

References
----------
.. [Lin26] Y. Lin, B. Xue, M. Zhang, S. Schofield and R. Green, "Progressive
   Per-Branch Depth Optimization for DEFOM-Stereo and SAM3 Joint Analysis in
   UAV Forestry Applications", Sections "Version 5" and "Version 6".
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from numpy.typing import ArrayLike

from stages._validate import check_int, check_real
from stages.depth._statistics import (
    _MAD_TO_SIGMA,
    BoolImage,
    FloatImage,
    _box_sum,
    _local_stats,
    _prepare,
)

__all__ = ["local_mad", "local_outliers", "median_smooth", "spatial_consensus"]


def local_outliers(depth: ArrayLike, mask: ArrayLike, *, window: int = 7, beta: float = 2.0) -> FloatImage:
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


def median_smooth(depth: ArrayLike, mask: ArrayLike, *, window: int = 5, device: str | None = None) -> FloatImage:
    r"""V5 phase 4: median filter restricted to the branch.

    Parameters
    ----------
    depth : (M, N) ndarray of float
        Branch crop of depth in mm, NaN where invalid.
    mask : (M, N) ndarray of bool
        The branch's pixels.
    window : int, optional
        Odd side of the square window (>= 1).
    device : str, optional
        A torch device for the window medians (None: the compiled kernels;
        the same values either way).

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
        out[valid] = _local_stats(out, valid, window, with_mad=False, device=device).median
    return out


def spatial_consensus(
    depth: ArrayLike,
    mask: ArrayLike,
    *,
    window: int = 11,
    gamma: float = 2.0,
    min_consensus: float = 0.3,
    consensus: Literal["density", "window", "neighbours"] = "density",
    device: str | None = None,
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
    device : str, optional
        A torch device for the window statistics (None: the compiled
        kernels; the same values either way).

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
    stats = _local_stats(out, valid, window, band=band if consensus == "window" else None, device=device)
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


def _against(out: FloatImage, valid: BoolImage, window: int, chosen: BoolImage, median: np.ndarray, tolerance: np.ndarray) -> np.ndarray:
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


def local_mad(depth: ArrayLike, mask: ArrayLike, *, window: int = 7, tau_l: float = 3.0, device: str | None = None) -> FloatImage:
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
    device : str, optional
        A torch device for the window statistics (None: the compiled
        kernels; the same values either way).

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
    stats = _local_stats(out, valid, window, device=device)
    assert stats.mad is not None
    values = out[valid]
    limit = np.float32(tau_l * _MAD_TO_SIGMA) * stats.mad
    flagged = (stats.mad > 0) & (np.abs(values - stats.median) > limit)
    values[flagged] = stats.median[flagged]
    out[valid] = values
    return out
