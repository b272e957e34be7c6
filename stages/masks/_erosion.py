"""Erosion of V2 and the skeleton-preserving erosion of V3 [Lin26]_.

V2 erodes each branch mask with an elliptical element and a radius
fallback; V3 replaces that with distance-transform erosion united with a
widened Lee skeleton [Lee94]_.

References
----------
.. [Lin26] Y. Lin, B. Xue, M. Zhang, S. Schofield and R. Green, "Progressive
   Per-Branch Depth Optimization for DEFOM-Stereo and SAM3 Joint Analysis in
   UAV Forestry Applications", Sections "Version 2" to "Version 4".
.. [Lee94] T.-C. Lee, R. L. Kashyap and C.-N. Chu, "Building skeleton models
   via 3-D medial surface/axis thinning algorithms", CVGIP: Graphical Models
   and Image Processing 56(6):462-478, 1994.
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import lru_cache

import cv2
import numpy as np

from stages._validate import check_int, check_mask
from stages.masks._crops import (
    FrameEdge,
    _ellipse,
    _framed,
    _paste,
    _squared_distance,
    mask_bbox,
)

__all__ = ["erode", "lee_skeleton", "skeleton_erode"]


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
        eroded = cv2.erode(framed, _ellipse(used), borderType=cv2.BORDER_CONSTANT, borderValue=0)[inner]
        if eroded.any():
            break
    return _paste(mask.shape, box, eroded.astype(bool)), used


def skeleton_erode(
    mask: np.ndarray,
    *,
    radius: int = 15,
    skeleton_radius: int | None = None,
    min_skeleton_radius: int = 3,
    frame_edge: FrameEdge = "open",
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
        :math:`\max(r_{s,min}, \lfloor r_e / 4 \rfloor)` (3 for the default
        :math:`r_e = 15`).
    min_skeleton_radius : int, optional
        :math:`r_{s,min}`, the paper's 3 px in :math:`r_s = \max(3, r_e/4)`.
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
        skeleton_radius = max(check_int(min_skeleton_radius, "min_skeleton_radius", minimum=0), radius // 4)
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
    from stages.masks import _kernels  # lazy, for start-up: numba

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
