"""Branch-wide outlier removal: the IQR and z-score rounds of V5 and the modified z-score
(MAD) rounds of V6 [Lin26]_, [IH93]_, [Leys13]_.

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
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from stages._validate import check_int, check_real
from stages.depth._statistics import (
    FloatImage,
    _prepare,
    _replace_rounds,
    _sorted_median_mad,
)

__all__ = ["iqr_outliers", "mad_global", "zscore_outliers"]


_MODIFIED_Z = 0.6745


def iqr_outliers(depth: ArrayLike, mask: ArrayLike, *, alpha: float = 1.5, max_rounds: int = 3) -> FloatImage:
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


def mad_global(depth: ArrayLike, mask: ArrayLike, *, tau_mad: float = 3.5, max_rounds: int = 3) -> FloatImage:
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
        ordered = np.concatenate((kept[:at], np.full(ordered.size - kept.size, median), kept[at:]))
    out[valid] = values
    return out
