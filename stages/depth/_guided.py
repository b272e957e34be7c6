"""V6's RGB-guided filter [He13]_ with the paper's multi-channel guidance [Lin26]_.

References
----------
.. [Lin26] Y. Lin, B. Xue, M. Zhang, S. Schofield and R. Green, "Progressive
   Per-Branch Depth Optimization for DEFOM-Stereo and SAM3 Joint Analysis in
   UAV Forestry Applications", Sections "Version 5" and "Version 6".
.. [He13] K. He, J. Sun, X. Tang, "Guided Image Filtering", IEEE TPAMI
   35(6), 2013.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np
from numpy.typing import ArrayLike

from stages._validate import check_image, check_int, check_real
from stages.depth._statistics import FloatImage, _prepare

__all__ = ["guidance_image", "guided_filter"]


# ITU-R BT.601 luma weights of R, G, B (OpenCV's RGB2GRAY).
_LUMA = (0.299, 0.587, 0.114)


def guidance_image(image: ArrayLike, *, weights: Sequence[float] = (0.4, 0.3, 0.15, 0.15)) -> FloatImage:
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
    check_image(image)
    try:
        w = np.asarray(weights, dtype=np.float64)
    except (TypeError, ValueError):
        w = np.full(1, np.nan)
    if w.shape != (4,) or not np.all(np.isfinite(w)) or np.any(w < 0) or not w.sum() > 0:
        raise ValueError(f"weights must be 4 finite non-negative numbers with a positive sum, got {weights!r}")
    rgb = image.astype(np.float32) / np.float32(255)
    lab = cv2.cvtColor(rgb, cv2.COLOR_RGB2Lab)
    w = w / w.sum()
    # Both terms are affine maps of a 3-channel image, one pass each: the
    # luma weights of RGB2GRAY, and the Lab channels' scalings and offsets.
    gray_term = cv2.transform(rgb, (w[0] * np.array([_LUMA])).astype(np.float32))
    lab_term = cv2.transform(
        lab,
        np.array([[w[1] / 100, w[2] / 255, w[3] / 255, (w[2] + w[3]) * 128 / 255]], dtype=np.float32),
    )
    return cv2.add(gray_term, lab_term)  # type: ignore[return-value]  # OpenCV's stubs lose the dtype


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
        raise ValueError(f"guidance must have the shape of depth {out.shape}, got {guide.shape}")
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
