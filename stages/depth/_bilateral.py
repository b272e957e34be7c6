"""V6's adaptive bilateral filter [TM98]_: a depth bandwidth matched to each branch [Lin26]_.

References
----------
.. [Lin26] Y. Lin, B. Xue, M. Zhang, S. Schofield and R. Green, "Progressive
   Per-Branch Depth Optimization for DEFOM-Stereo and SAM3 Joint Analysis in
   UAV Forestry Applications", Sections "Version 5" and "Version 6".
.. [TM98] C. Tomasi, R. Manduchi, "Bilateral Filtering for Gray and Color
   Images", ICCV 1998.
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from stages._validate import check_int, check_real
from stages.depth._statistics import (
    _MAD_TO_SIGMA,
    BoolImage,
    FloatImage,
    _prepare,
    _sorted_median_mad,
)

__all__ = ["adaptive_bilateral", "branch_sigma_d"]


# Stand-in value of invalid pixels in the bilateral filter: its distance to
# any valid (normalised) depth is so large that exp(-d^2) underflows to
# exactly 0, while d^2 ~ 1e36 still fits in float32.
_FAR = np.float32(1e18)


# Rows per block of the bilateral kernel (at least its radius) and of the
# guided filter: blocks are the unit of parallel work, and their size fixes
# the order of additions, so results do not depend on the thread count.
_BILATERAL_BLOCK = 16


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
    numerator, denominator = _bilateral_sums(unit, valid, radius, sigma_s, disc=footprint == "disc")
    out[valid] = values + np.float32(scale) * (numerator[valid] / denominator[valid])
    return out


@lru_cache(maxsize=16)
def _footprint(radius: int, sigma_s: float, disc: bool) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float32]]:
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


def _bilateral_sums(unit: FloatImage, valid: BoolImage, radius: int, sigma_s: float, *, disc: bool) -> tuple[FloatImage, FloatImage]:
    r"""Sums :math:`\sum_j w\,(u_j - u_i)` and :math:`\sum_j w` over the footprint.

    ``unit`` is depth divided by :math:`\sqrt 2\,\sigma_d`, so the range
    weight is :math:`e^{-(u_i - u_j)^2}`; invalid pixels hold ``_FAR``,
    which makes their weight to any valid pixel exactly 0. The compiled
    kernel (:func:`stages.depth._kernels.bilateral_sums`) visits one offset of each
    symmetric pair, only between the first and last valid pixel of each row,
    and adds each pair's weight to both ends; the centre's own weight 1
    starts the denominator.
    """
    from stages.depth import _kernels  # lazy, for start-up: numba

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
