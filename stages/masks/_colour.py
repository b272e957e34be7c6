"""The colour validation of V4 [Lin26]_: a CIELAB Gaussian colour model fitted on a deep
core of the mask, and the Mahalanobis distance [Mah36]_ that rejects off-colour pixels.

References
----------
.. [Lin26] Y. Lin, B. Xue, M. Zhang, S. Schofield and R. Green, "Progressive
   Per-Branch Depth Optimization for DEFOM-Stereo and SAM3 Joint Analysis in
   UAV Forestry Applications", Sections "Version 2" to "Version 4".
.. [Mah36] P. C. Mahalanobis, "On the generalised distance in statistics",
   Proceedings of the National Institute of Sciences of India 2:49-55, 1936.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from stages._validate import check_image, check_int, check_mask, check_real
from stages.masks._crops import FrameEdge, _paste, _squared_distance, mask_bbox

__all__ = ["ColorModel", "color_validate", "core_region", "fit_color_model", "mahalanobis", "rgb_to_lab"]


def _check_lab(lab: np.ndarray, shape: tuple[int, ...]) -> None:
    if not isinstance(lab, np.ndarray) or lab.shape != (*shape, 3):
        raise ValueError(f"lab must be an ndarray of shape {(*shape, 3)} matching the mask, got shape={getattr(lab, 'shape', None)}")


def rgb_to_lab(image: np.ndarray) -> np.ndarray:
    r"""Convert an RGB ``uint8`` image to CIELAB (D65 white, 2 degree observer).

    Parameters
    ----------
    image : (H, W, 3) ndarray of uint8
        RGB image (sRGB gamma).

    Returns
    -------
    lab : (H, W, 3) ndarray of float32
        :math:`[L, a, b]` with :math:`L \in [0, 100]` and :math:`a, b` in
        about :math:`[-128, 127]` (OpenCV's float conversion of RGB in [0, 1]).
    """
    check_image(image)
    return cv2.cvtColor(image.astype(np.float32) * np.float32(1 / 255), cv2.COLOR_RGB2Lab)


def core_region(
    mask: np.ndarray, *, core_radius: int = 25, min_pixels: int = 100, frame_edge: FrameEdge = "open"
) -> tuple[np.ndarray, int]:
    r"""Deep core of a mask, the support of its colour model (V4 stage 2).

    Parameters
    ----------
    mask : (H, W) ndarray of bool
        Branch mask :math:`M_k`.
    core_radius : int, optional
        Initial core radius :math:`r_c` (paper: 25).
    min_pixels : int, optional
        Smallest acceptable core size (paper: 100).
    frame_edge : {"open", "background"}, optional
        What lies beyond the image (see the module's conventions).

    Returns
    -------
    core : (H, W) ndarray of bool
        :math:`C_k`, a subset of `mask`.
    used : int
        The radius :math:`r` with ``core == mask & (D >= r)``; 0 for an empty
        mask.

    Notes
    -----
    .. math:: C_k = \{(x, y) : \mathcal{D}_{M_k}(x, y) \ge r\}

    with :math:`\mathcal{D}` as in :func:`skeleton_erode`. The paper reduces
    :math:`r_c` "progressively" while :math:`|C_k| < 100`; here the schedule
    is :math:`r = r_c, r_c - 1, \dots, 1`, and the first radius that gives at
    least `min_pixels` pixels is found in closed form from one distance
    transform: it is :math:`\min(r_c, \lfloor d_{(m)} \rfloor)` where
    :math:`d_{(m)}` is the `min_pixels`-th largest distance in the mask. Every
    mask pixel has :math:`\mathcal{D} \ge 1`, so a mask with fewer than
    `min_pixels` pixels gets itself as core, with :math:`r = \min(r_c, 1)`.
    """
    check_mask(mask)
    core_radius = check_int(core_radius, "core_radius", minimum=0)
    min_pixels = check_int(min_pixels, "min_pixels", minimum=1)
    box = mask_bbox(mask)
    if box is None:
        return mask.copy(), 0
    crop = mask[box]
    # Squared distances clipped at r_c: exact below r_c, which is all the
    # radius choice and the comparison need (floor(d) is isqrt(d^2)).
    squared = _squared_distance(crop, core_radius, box, mask.shape, frame_edge)
    inside = squared[crop]
    if inside.size < min_pixels:
        return mask.copy(), min(core_radius, 1)
    kth = inside.size - min_pixels
    used = min(core_radius, math.isqrt(int(np.partition(inside, kth)[kth])))
    return _paste(mask.shape, box, crop & (squared >= used * used)), used


@dataclass(frozen=True, slots=True, eq=False)
class ColorModel:
    r"""Gaussian colour model of one branch in CIELAB.

    Parameters
    ----------
    mean : (3,) array_like
        :math:`\boldsymbol{\mu}_k`.
    covariance : (3, 3) array_like
        :math:`\boldsymbol{\Sigma}_k + \epsilon I`, symmetric positive
        definite.

    Attributes
    ----------
    whitening : (3, 3) ndarray of float64
        :math:`W = L^{-1}` for the Cholesky factor
        :math:`\boldsymbol{\Sigma} = L L^T`, so that
        :math:`d_M = \lVert W(\mathbf{x} - \boldsymbol{\mu}) \rVert`.
        Derived; all arrays are read-only.
    """

    mean: np.ndarray
    covariance: np.ndarray
    whitening: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        mean = np.array(self.mean, dtype=np.float64)
        cov = np.array(self.covariance, dtype=np.float64)
        if mean.shape != (3,) or cov.shape != (3, 3):
            raise ValueError(f"mean must have shape (3,) and covariance (3, 3), got {mean.shape} and {cov.shape}")
        if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(cov))):
            raise ValueError("mean and covariance must be finite")
        if not np.allclose(cov, cov.T):
            raise ValueError(f"covariance must be symmetric, got {cov.tolist()}")
        try:
            chol = np.linalg.cholesky(cov)
        except np.linalg.LinAlgError:
            raise ValueError(f"covariance must be symmetric positive definite, got {cov.tolist()}") from None
        whitening = np.linalg.inv(chol)
        for name, value in (("mean", mean), ("covariance", cov), ("whitening", whitening)):
            value.setflags(write=False)
            object.__setattr__(self, name, value)


def fit_color_model(lab: np.ndarray, core: np.ndarray, *, eps: float = 1e-3) -> ColorModel:
    r"""Fit the Gaussian CIELAB model of a core region (V4 stage 2).

    Parameters
    ----------
    lab : (H, W, 3) ndarray
        CIELAB image, e.g. from :func:`rgb_to_lab`.
    core : (H, W) ndarray of bool
        Core region :math:`C_k`; must not be empty.
    eps : float, optional
        Regularisation :math:`\epsilon` added to the covariance diagonal
        (paper: :math:`10^{-3}`).

    Returns
    -------
    ColorModel

    Notes
    -----
    .. math::

        \boldsymbol{\mu}_k = \frac{1}{|C_k|} \sum_{C_k} \mathbf{L}(x, y), \qquad
        \boldsymbol{\Sigma}_k = \frac{1}{\max(|C_k| - 1, 1)}
            \sum_{C_k} (\mathbf{L} - \boldsymbol{\mu}_k)
            (\mathbf{L} - \boldsymbol{\mu}_k)^T + \epsilon I

    the unbiased sample covariance (as ``numpy.cov``); the ``max`` only
    matters for a one-pixel core, whose scatter is zero.
    """
    check_mask(core, "core")
    _check_lab(lab, core.shape)
    eps = check_real(eps, "eps", low=0.0)
    from stages.masks import _kernels  # lazy, for start-up: numba

    mean = np.empty(3)
    scatter = np.empty((3, 3))
    count = _kernels.color_moments(_as_float(lab), core, mean, scatter)
    if count == 0:
        raise ValueError("core is empty: a colour model needs at least one pixel")
    return ColorModel(mean, scatter / max(count - 1, 1) + eps * np.eye(3))


def mahalanobis(lab: np.ndarray, model: ColorModel) -> np.ndarray:
    r"""Mahalanobis distance of CIELAB vectors to a colour model [Mah36]_.

    Parameters
    ----------
    lab : (..., 3) ndarray
        CIELAB vectors.
    model : ColorModel

    Returns
    -------
    d : (...) ndarray of float64

    Notes
    -----
    .. math::

        d_M = \sqrt{(\mathbf{L} - \boldsymbol{\mu}_k)^T \boldsymbol{\Sigma}_k^{-1}
              (\mathbf{L} - \boldsymbol{\mu}_k)}
            = \lVert W (\mathbf{L} - \boldsymbol{\mu}_k) \rVert

    computed through the whitening matrix, which keeps :math:`d_M \ge 0`
    exactly.
    """
    lab = np.asarray(lab)
    if lab.ndim < 1 or lab.shape[-1] != 3:
        raise ValueError(f"lab must have a last axis of length 3, got shape={lab.shape}")
    pixels = _as_float(lab).reshape(-1, 1, 3)
    return _mahalanobis_image(pixels, np.ones(pixels.shape[:2], dtype=bool), model).reshape(lab.shape[:-1])


def _as_float(lab: np.ndarray) -> np.ndarray:
    # float32 and float64 go to the kernels as they are; anything else
    # becomes float64 (one compiled variant fewer).
    return lab if lab.dtype in (np.float32, np.float64) else lab.astype(np.float64)


def _mahalanobis_image(lab: np.ndarray, region: np.ndarray, model: ColorModel) -> np.ndarray:
    """:math:`d_M` at the pixels of `region` of an (H, W, 3) image, 0 elsewhere."""
    from stages.masks import _kernels  # lazy, for start-up: numba

    out = np.zeros(region.shape)
    _kernels.mahalanobis(lab, region, model.mean, model.whitening, out)
    return out


def color_validate(
    mask: np.ndarray,
    lab: np.ndarray,
    *,
    core_radius: int = 25,
    min_core_pixels: int = 100,
    tau_m: float = 3.5,
    eps: float = 1e-3,
    core_source: np.ndarray | None = None,
    frame_edge: FrameEdge = "open",
) -> tuple[np.ndarray, ColorModel | None]:
    r"""Reject mask pixels whose colour is far from the mask's core (V4 stage 2).

    Parameters
    ----------
    mask : (H, W) ndarray of bool
        Branch mask :math:`M_k`.
    lab : (H, W, 3) ndarray
        CIELAB image, e.g. from :func:`rgb_to_lab`.
    core_radius, min_core_pixels : int, optional
        See :func:`core_region` (paper: 25 and 100).
    tau_m : float, optional
        Rejection threshold :math:`\tau_M > 0` (paper: 3.5).
    eps : float, optional
        See :func:`fit_color_model` (paper: :math:`10^{-3}`).
    core_source : (H, W) ndarray of bool, optional
        The mask whose core :math:`C_k` the model is fitted on; default
        `mask` itself. The paper computes the core from "the branch mask
        :math:`M_k`", which after V4 stage 1 may mean the skeleton-eroded
        mask or the segmenter's original one; this lets the caller choose.
    frame_edge : {"open", "background"}, optional
        What lies beyond the image, for the core (see the module's
        conventions).

    Returns
    -------
    validated : (H, W) ndarray of bool
        :math:`\{(x, y) \in M_k : d_M(x, y) \le \tau_M\}`, a subset of `mask`.
    model : ColorModel or None
        The model fitted on the core of `core_source`; None when `mask` or
        `core_source` is empty (the validated mask is then empty or `mask`).
    """
    check_mask(mask)
    _check_lab(lab, mask.shape)
    tau_m = check_real(tau_m, "tau_m", low=0.0, low_open=True)
    eps = check_real(eps, "eps", low=0.0)
    core_radius = check_int(core_radius, "core_radius", minimum=0)
    min_core_pixels = check_int(min_core_pixels, "min_core_pixels", minimum=1)
    if core_source is None:
        core_source = mask
    check_mask(core_source, "core_source")
    box = mask_bbox(mask)
    if box is None:
        return mask.copy(), None
    if core_source is not mask:
        if not core_source.any():
            return mask.copy(), None
        box = mask_bbox(mask | core_source)
    crop = mask[box]
    lab_crop = lab[box]
    core = core_region(core_source, core_radius=core_radius, min_pixels=min_core_pixels, frame_edge=frame_edge)[0][box]
    model = fit_color_model(lab_crop, core, eps=eps)
    validated = crop & (_mahalanobis_image(_as_float(lab_crop), crop, model) <= tau_m)
    return _paste(mask.shape, box, validated), model  # type: ignore[arg-type]  # an empty mask has returned above
