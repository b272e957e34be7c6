"""Mask-refinement maths of the paper's Versions 2, 3 and 4.

V2 erodes each branch mask with an elliptical element and a radius fallback,
V3 replaces that with distance-transform erosion united with a widened Lee
skeleton, and V4 adds a CIELAB Gaussian colour model (fitted on a deep core of
the mask) that rejects off-colour pixels, removes small fragments and
arbitrates pixels claimed by several branches.

Conventions shared by every function here:

* a mask is a 2-D ``bool`` array ``(H, W)``; a stack of masks is ``(K, H, W)``;
  the image is RGB ``uint8`` ``(H, W, 3)``;
* what lies beyond the image is ``frame_edge``: ``"open"`` (default) takes a
  mask that touches the frame edge to go on beyond it, so it is not eroded
  from that edge and its distance transform ignores it, as OpenCV's erosion
  (its default border value) and scipy's ``distance_transform_edt`` do;
  ``"background"`` counts the outside as background, which strips an extra
  band off every branch that leaves the picture;
* work is done on each mask's bounding-box crop (padded where an operation
  needs it), so cost scales with the branch, not the frame; inputs are never
  modified and new arrays are returned.

References
----------
.. [Lin26] Y. Lin, B. Xue, M. Zhang, S. Schofield and R. Green, "Progressive
   Per-Branch Depth Optimization for DEFOM-Stereo and SAM3 Joint Analysis in
   UAV Forestry Applications", Sections "Version 2" to "Version 4".
.. [Lee94] T.-C. Lee, R. L. Kashyap and C.-N. Chu, "Building skeleton models
   via 3-D medial surface/axis thinning algorithms", CVGIP: Graphical Models
   and Image Processing 56(6):462-478, 1994.
.. [Mah36] P. C. Mahalanobis, "On the generalised distance in statistics",
   Proceedings of the National Institute of Sciences of India 2:49-55, 1936.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Literal

import cv2
import numpy as np

from stages._validate import check_int, check_mask, check_real

__all__ = [
    "ColorModel",
    "color_validate",
    "component_clean",
    "core_region",
    "erode",
    "fit_color_model",
    "mahalanobis",
    "mask_bbox",
    "overlap_resolve",
    "rgb_to_lab",
    "skeleton_erode",
]

Box = tuple[slice, slice]
FrameEdge = Literal["open", "background"]


# --------------------------------------------------------------------------
# validation helpers


def _check_lab(lab: np.ndarray, shape: tuple[int, ...]) -> None:
    if not isinstance(lab, np.ndarray) or lab.shape != (*shape, 3):
        raise ValueError(
            f"lab must be an ndarray of shape {(*shape, 3)} matching the mask, "
            f"got shape={getattr(lab, 'shape', None)}"
        )




# --------------------------------------------------------------------------
# crop helpers


def mask_bbox(mask: np.ndarray, *, pad: int = 0) -> Box | None:
    """Bounding box of a mask's True pixels, grown by `pad` and clipped.

    Parameters
    ----------
    mask : (H, W) ndarray of bool
        The mask.
    pad : int, optional
        Margin added on every side before clipping to the frame.

    Returns
    -------
    box : tuple of two slices or None
        ``(rows, cols)`` such that ``mask[box]`` holds every True pixel;
        None when the mask is empty.

    Examples
    --------
    >>> m = np.zeros((5, 6), bool); m[1:3, 2] = True
    >>> mask_bbox(m, pad=1)
    (slice(0, 4, None), slice(1, 4, None))
    """
    check_mask(mask)
    pad = check_int(pad, "pad", minimum=0)
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return None
    cols = np.flatnonzero(mask[rows[0] : rows[-1] + 1].any(axis=0))
    height, width = mask.shape
    return (
        slice(max(int(rows[0]) - pad, 0), min(int(rows[-1]) + 1 + pad, height)),
        slice(max(int(cols[0]) - pad, 0), min(int(cols[-1]) + 1 + pad, width)),
    )


def _paste(shape: tuple[int, int], box: Box, crop: np.ndarray) -> np.ndarray:
    out = np.zeros(shape, dtype=bool)
    out[box] = crop
    return out


@lru_cache(maxsize=64)
def _ellipse(radius: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))


def squared_distance(crop: np.ndarray) -> np.ndarray:
    """D^2 (int64) at the crop's pixels, 0 elsewhere: D the exact Euclidean distance to the nearest background
    pixel, the crop's outside counting as background.

    OpenCV's precise distance transform (Felzenszwalb and Huttenlocher's
    algorithm) gives D in float32; D^2 is an integer below 2^24 for any crop
    of an image, which rounding the square of that float gives back exactly,
    whatever rounding OpenCV's vector code did.
    """
    framed = cv2.copyMakeBorder(crop.view(np.uint8), 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=0)
    distance = cv2.distanceTransform(framed, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)[1:-1, 1:-1].astype(np.float64)
    return np.rint(distance * distance).astype(np.int64)


def _squared_distance(crop: np.ndarray, limit: int, box: Box, shape: tuple[int, int], frame_edge: FrameEdge) -> np.ndarray:
    """``min(D^2, limit^2)`` (int32) at the pixels of the crop ``box`` of a frame of ``shape`` (see
    :func:`squared_distance`), what lies beyond the frame being ``frame_edge``; every caller compares D with a
    radius of at most ``limit``."""
    framed, inner = _framed(crop, box, shape, limit, frame_edge)
    return np.minimum(squared_distance(framed)[inner], limit * limit).astype(np.int32)



def _framed(crop: np.ndarray, box: Box, shape: tuple[int, int], margin: int, frame_edge: FrameEdge) -> tuple[np.ndarray, Box]:
    """The crop as uint8 with a ``margin`` of foreground on the sides where it meets the frame's edge, when
    ``frame_edge`` is ``"open"``, and the slices of the crop within it; the crop itself when nothing is open."""
    if frame_edge not in ("open", "background"):
        raise ValueError(f"frame_edge must be 'open' or 'background', got {frame_edge!r}")
    rows, cols = box
    at_edge = ((rows.start == 0, rows.stop == shape[0]), (cols.start == 0, cols.stop == shape[1]))
    image = crop.astype(np.uint8)
    if frame_edge == "background" or margin == 0 or not any(any(pair) for pair in at_edge):
        return image, (slice(None), slice(None))
    fill = tuple(tuple(int(edge) for edge in pair) for pair in at_edge)
    padded = np.pad(image, margin, constant_values=fill)
    return padded, (slice(margin, margin + crop.shape[0]), slice(margin, margin + crop.shape[1]))


# --------------------------------------------------------------------------
# V2 and V3: geometric erosion


def _erosion_schedule(radius: int, fallback: Sequence[object] | None) -> list[int]:
    if fallback is not None:
        return [radius] + [check_int(r, "fallback", minimum=0) for r in fallback]
    schedule = [radius]
    for candidate in (radius // 2, radius // 4, 3, 1):
        if 1 <= candidate < schedule[-1]:
            schedule.append(candidate)
    return schedule


def erode(
    mask: np.ndarray, *, radius: int = 15, fallback: Sequence[int] | None = None, frame_edge: FrameEdge = "open"
) -> tuple[np.ndarray, int]:
    r"""Morphological erosion with a radius fallback (V2 of [Lin26]_).

    Parameters
    ----------
    mask : (H, W) ndarray of bool
        Branch mask :math:`M_k`.
    radius : int, optional
        Erosion radius :math:`r_e` in pixels (paper: 15).
    fallback : sequence of int, optional
        Radii tried in order, verbatim, whenever the previous erosion left no
        pixel. None means the paper's :math:`\{r_e/2, r_e/4, 3, 1\}`, rounded
        down, keeping only values >= 1 that are strictly smaller than the
        previous radius kept (so 15 gives 15, 7, 3, 1 and 4 gives 4, 2, 1).
    frame_edge : {"open", "background"}, optional
        What lies beyond the image (see the module's conventions).

    Returns
    -------
    eroded : (H, W) ndarray of bool
        :math:`M_k \ominus \mathcal{E}_r`, a subset of `mask`.
    used : int
        The radius of the last erosion tried. When `eroded` is empty every
        radius of the schedule emptied the mask (an empty input returns the
        last radius of the schedule).

    Notes
    -----
    .. math:: M_k^{\text{eroded}} = M_k \ominus \mathcal{E}_{r}

    where :math:`\mathcal{E}_r` is OpenCV's elliptical structuring element of
    size :math:`(2r+1) \times (2r+1)`. With ``frame_edge="background"`` a
    mask touching the frame edge also loses a band of width :math:`r` along
    that edge; ``"open"`` (OpenCV's own default border) does not.
    """
    check_mask(mask)
    radius = check_int(radius, "radius", minimum=0)
    schedule = _erosion_schedule(radius, fallback)
    box = mask_bbox(mask)
    if box is None:
        return mask.copy(), schedule[-1]
    framed, inner = _framed(mask[box], box, mask.shape, max(schedule) + 1, frame_edge)
    for used in schedule:
        eroded = cv2.erode(
            framed, _ellipse(used), borderType=cv2.BORDER_CONSTANT, borderValue=0
        )[inner]
        if eroded.any():
            break
    return _paste(mask.shape, box, eroded.astype(bool)), used


def skeleton_erode(
    mask: np.ndarray, *, radius: int = 15, skeleton_radius: int | None = None, frame_edge: FrameEdge = "open"
) -> np.ndarray:
    r"""Skeleton-preserving erosion (V3 of [Lin26]_, also V4 stage 1).

    Parameters
    ----------
    mask : (H, W) ndarray of bool
        Branch mask :math:`M_k`.
    radius : int, optional
        Erosion radius :math:`r_e` (paper: 15).
    skeleton_radius : int, optional
        Skeleton dilation radius :math:`r_s`; None means
        :math:`\max(3, \lfloor r_e / 4 \rfloor)` (3 for the default
        :math:`r_e = 15`).
    frame_edge : {"open", "background"}, optional
        What lies beyond the image, for :math:`\mathcal{D}` (see the
        module's conventions).

    Returns
    -------
    refined : (H, W) ndarray of bool
        :math:`M_k^{\text{skel}}`, a subset of `mask`.

    Notes
    -----
    .. math::

        M_k^{\text{dist}} &= \{(x, y) : \mathcal{D}(x, y) \ge r_e\} \\
        \mathcal{S}_k^{\text{wide}} &= \mathcal{S}(M_k) \oplus \mathcal{E}_{r_s} \\
        M_k^{\text{skel}} &= (M_k^{\text{dist}} \cup \mathcal{S}_k^{\text{wide}}) \cap M_k

    :math:`\mathcal{D}` is the exact Euclidean distance from each foreground
    pixel to the nearest background pixel, so a pixel 4-adjacent to
    background has :math:`\mathcal{D} = 1`; pixels beyond the frame are
    background only with ``frame_edge="background"``. It is computed in integer arithmetic as
    :math:`\min(\mathcal{D}^2, r_e^2)`, which settles
    :math:`\mathcal{D} \ge r_e` exactly. :math:`\mathcal{S}` is the Lee
    skeleton [Lee94]_ of the original mask, identical to
    ``skimage.morphology.skeletonize(method="lee")`` but computed by a
    compiled 2-D version of scikit-image's algorithm, and
    :math:`\mathcal{E}_{r_s}` OpenCV's elliptical element. Because the
    widened skeleton survives where :math:`M_k^{\text{dist}}` is empty, a
    branch thinner than :math:`2 r_e` stays connected.
    """
    check_mask(mask)
    radius = check_int(radius, "radius", minimum=0)
    if skeleton_radius is None:
        skeleton_radius = max(3, radius // 4)
    skeleton_radius = check_int(skeleton_radius, "skeleton_radius", minimum=0)
    box = mask_bbox(mask)
    if box is None:
        return mask.copy()
    crop = mask[box]
    wide = cv2.dilate(
        lee_skeleton(crop),
        _ellipse(skeleton_radius),
        borderType=cv2.BORDER_CONSTANT,
        borderValue=0,
    ).view(bool)
    refined = ((_squared_distance(crop, radius, box, mask.shape, frame_edge) >= radius * radius) | wide) & crop
    return _paste(mask.shape, box, refined)


def lee_skeleton(crop: np.ndarray) -> np.ndarray:
    """Lee skeleton of a crop as uint8 0/1, the crop's outside as background.

    The result is that of ``skimage.morphology.skeletonize(np.pad(crop, 1),
    method="lee")[1:-1, 1:-1]``, computed by a compiled 2-D kernel.
    """
    from stages import _kernels  # here: numba is slow to import

    # The background frame lets the kernel read every neighbour unchecked.
    image = np.pad(crop, 1).view(np.uint8)
    _kernels.lee_thin(image, *_lee_tables())
    return image[1:-1, 1:-1]


# Neighbour n of the 8-neighbour code used by the thinning kernel.
_NEIGHBOURS = ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1))


def _euler_number(patch: np.ndarray) -> int:
    """Components (8-connected) minus holes (4-connected) of a framed patch."""
    components = cv2.connectedComponents(patch, connectivity=8)[0] - 1
    background = cv2.connectedComponents(1 - patch, connectivity=4)[0] - 1
    return components - (background - 1)  # one background region is the outside


@lru_cache(maxsize=1)
def _lee_tables() -> tuple[np.ndarray, np.ndarray]:
    r"""Lee's point tests for every 3x3 neighbourhood of a 2-D foreground pixel.

    Lee et al. [Lee94]_ remove a border point :math:`p` if it is not an end
    point (exactly one foreground neighbour), its removal keeps the Euler
    characteristic (their Euler table :math:`\delta G_{26}`) and it is
    simple (its foreground neighbours form one 26-connected set). For a
    2-D image, a single slice of a 3-D volume, the 26-neighbourhood is the
    3x3 one and the 3-D Euler characteristic is the planar one with 8- and
    4-connectivity (components minus holes), which depends only on the
    3x3 neighbourhood. Returns ``(deletable, simple)``, indexed by the
    8-bit neighbour code; a point with no foreground neighbour counts as
    simple, as in scikit-image.
    """
    deletable = np.zeros(256, dtype=bool)
    simple = np.zeros(256, dtype=bool)
    for code in range(256):
        patch = np.zeros((5, 5), dtype=np.uint8)
        for n, (dy, dx) in enumerate(_NEIGHBOURS):
            patch[2 + dy, 2 + dx] = (code >> n) & 1
        simple[code] = cv2.connectedComponents(patch, connectivity=8)[0] - 1 <= 1
        with_centre = patch.copy()
        with_centre[2, 2] = 1
        keeps_euler = _euler_number(with_centre) == _euler_number(patch)
        deletable[code] = code.bit_count() != 1 and keeps_euler and simple[code]
    for table in (deletable, simple):
        table.setflags(write=False)
    return deletable, simple


# --------------------------------------------------------------------------
# V4: colour model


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
    if (
        not isinstance(image, np.ndarray)
        or image.dtype != np.uint8
        or image.ndim != 3
        or image.shape[2] != 3
    ):
        raise ValueError(
            "image must be an (H, W, 3) uint8 ndarray, got "
            f"dtype={getattr(image, 'dtype', None)} shape={getattr(image, 'shape', None)}"
        )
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
            raise ValueError(
                f"mean must have shape (3,) and covariance (3, 3), got {mean.shape} "
                f"and {cov.shape}"
            )
        if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(cov))):
            raise ValueError("mean and covariance must be finite")
        if not np.allclose(cov, cov.T):
            raise ValueError(f"covariance must be symmetric, got {cov.tolist()}")
        try:
            chol = np.linalg.cholesky(cov)
        except np.linalg.LinAlgError:
            raise ValueError(
                f"covariance must be symmetric positive definite, got {cov.tolist()}"
            ) from None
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
    from stages import _kernels  # here: numba is slow to import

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
    return _mahalanobis_image(pixels, np.ones(pixels.shape[:2], dtype=bool), model).reshape(
        lab.shape[:-1]
    )


def _as_float(lab: np.ndarray) -> np.ndarray:
    # float32 and float64 go to the kernels as they are; anything else
    # becomes float64 (one compiled variant fewer).
    return lab if lab.dtype in (np.float32, np.float64) else lab.astype(np.float64)


def _mahalanobis_image(lab: np.ndarray, region: np.ndarray, model: ColorModel) -> np.ndarray:
    """:math:`d_M` at the pixels of `region` of an (H, W, 3) image, 0 elsewhere."""
    from stages import _kernels  # here: numba is slow to import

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
    return _paste(mask.shape, box, validated), model


# --------------------------------------------------------------------------
# V4: fragments and overlaps


def component_clean(
    mask: np.ndarray, *, min_fraction: float = 0.01, connectivity: int = 8
) -> np.ndarray:
    r"""Drop connected components much smaller than the largest (V4 stage 3).

    Parameters
    ----------
    mask : (H, W) ndarray of bool
        Mask after colour validation.
    min_fraction : float, optional
        Fraction of the largest component's area a component must reach to be
        kept, in [0, 1] (paper: 0.01).
    connectivity : {4, 8}, optional
        Pixel connectivity of the components.

    Returns
    -------
    clean : (H, W) ndarray of bool
        A subset of `mask`.

    Notes
    -----
    .. math::

        M_k^{\text{clean}} = \bigcup_{\{j : |R_j| \ge f \max_j |R_j|\}} R_j

    with :math:`f` = `min_fraction` and :math:`R_j` the connected regions.
    """
    check_mask(mask)
    min_fraction = check_real(min_fraction, "min_fraction", low=0.0, high=1.0)
    if connectivity not in (4, 8):
        raise ValueError(f"connectivity must be 4 or 8, got {connectivity!r}")
    box = mask_bbox(mask)
    if box is None:
        return mask.copy()
    crop = mask[box]
    _, labels, stats, _ = cv2.connectedComponentsWithStats(
        crop.view(np.uint8), connectivity=int(connectivity)
    )
    areas = stats[1:, cv2.CC_STAT_AREA]
    clean = mask.copy()
    # Dropped components are small: clear each within its own bounding box.
    for label in np.flatnonzero(areas < min_fraction * areas.max()) + 1:
        x, y, w, h = stats[label, :4]
        rows = slice(box[0].start + y, box[0].start + y + h)
        cols = slice(box[1].start + x, box[1].start + x + w)
        clean[rows, cols] &= labels[y : y + h, x : x + w] != label
    return clean


def _contested(masks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows and columns of the pixels claimed by two or more masks."""
    boxes = [mask_bbox(m) for m in masks]
    spans = np.array(
        [(b[0].start, b[0].stop, b[1].start, b[1].stop) for b in boxes if b is not None],
        dtype=np.int64,
    ).reshape(-1, 4)
    top = np.maximum.outer(spans[:, 0], spans[:, 0])
    bottom = np.minimum.outer(spans[:, 1], spans[:, 1])
    left = np.maximum.outer(spans[:, 2], spans[:, 2])
    right = np.minimum.outer(spans[:, 3], spans[:, 3])
    pairs = (bottom > top) & (right > left) & np.triu(np.ones_like(top, dtype=bool), 1)
    if not pairs.any():
        empty = np.empty(0, dtype=np.intp)
        return empty, empty
    # Only the box enclosing every pairwise box overlap can hold contested
    # pixels; counts are accumulated there, each mask over its own box only.
    r0, r1 = int(top[pairs].min()), int(bottom[pairs].max())
    c0, c1 = int(left[pairs].min()), int(right[pairs].max())
    count = np.zeros((r1 - r0, c1 - c0), dtype=np.min_scalar_type(len(masks)))
    for m, b in zip(masks, boxes):
        if b is None:
            continue
        y0, y1 = max(b[0].start, r0), min(b[0].stop, r1)
        x0, x1 = max(b[1].start, c0), min(b[1].stop, c1)
        if y1 > y0 and x1 > x0:
            count[y0 - r0 : y1 - r0, x0 - c0 : x1 - c0] += m[y0:y1, x0:x1]
    rows, cols = np.nonzero(count >= 2)
    return rows + r0, cols + c0


def overlap_resolve(
    masks: np.ndarray, lab: np.ndarray, models: Sequence[ColorModel | None]
) -> np.ndarray:
    r"""Give every pixel claimed by several masks to one of them (V4 stage 4).

    Parameters
    ----------
    masks : (K, H, W) ndarray of bool
        Branch masks, possibly overlapping.
    lab : (H, W, 3) ndarray
        CIELAB image, e.g. from :func:`rgb_to_lab`.
    models : sequence of K ColorModel or None
        Each mask's colour model (from :func:`color_validate`).

    Returns
    -------
    resolved : (K, H, W) ndarray of bool
        Pairwise disjoint masks, each a subset of its input, whose union is
        the union of `masks`; uncontested pixels are unchanged.

    Notes
    -----
    .. math:: k^*(x, y) = \arg\min_{k \in \mathcal{O}(x, y)} d_M^{(k)}(x, y)

    where :math:`\mathcal{O}(x, y)` are the masks claiming the pixel. Ties go
    to the lowest index. A claimant whose model is None never wins against
    one with a model; when every claimant is None the lowest index wins.
    :math:`d_M` is evaluated only at contested pixels, for their claimants.
    """
    if not isinstance(masks, np.ndarray) or masks.dtype != np.bool_ or masks.ndim != 3:
        raise ValueError(
            "masks must be a (K, H, W) bool ndarray, got "
            f"dtype={getattr(masks, 'dtype', None)} shape={getattr(masks, 'shape', None)}"
        )
    _check_lab(lab, masks.shape[1:])
    models = list(models)
    if len(models) != masks.shape[0]:
        raise ValueError(
            f"models must hold one entry per mask ({masks.shape[0]}), got {len(models)}"
        )
    for k, model in enumerate(models):
        if model is not None and not isinstance(model, ColorModel):
            raise ValueError(
                f"models[{k}] must be a ColorModel or None, got {type(model).__name__}"
            )
    resolved = masks.copy()
    rows, cols = _contested(masks)
    if rows.size == 0:
        return resolved
    claims = masks[:, rows, cols]
    colours = lab[rows, cols]
    # Ranking key per (claimant, pixel): d_M for modelled claimants, the
    # largest float for model-less ones, +inf for masks not claiming at all;
    # argmin's first-index rule then settles ties by index.
    key = np.full(claims.shape, np.inf)
    for k, model in enumerate(models):
        claimed = claims[k]
        if not claimed.any():
            continue
        key[k, claimed] = (
            np.finfo(np.float64).max if model is None else mahalanobis(colours[claimed], model)
        )
    winner = np.argmin(key, axis=0)
    resolved[:, rows, cols] = False
    resolved[winner, rows, cols] = True
    return resolved
