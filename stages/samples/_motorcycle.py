"""The Middlebury 2014 Motorcycle pair shipped with scikit-image.

A small real stereo pair with ground-truth disparity and calibration, plus
SAM-like instance masks derived from the ground truth, so the whole
pipeline can run and be checked without a camera, a GPU or model weights.
Regenerate the shipped masks with ``python -m stages.samples._motorcycle``.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import scipy.ndimage as ndi
import skimage.data
from skimage.morphology import disk

from stages._validate import check_image, check_int
from stages.io._mask_files import write_coco_rle

__all__ = [
    "MOTORCYCLE_CALIBRATION",
    "MOTORCYCLE_MASKS",
    "derive_motorcycle_masks",
    "read_motorcycle",
    "write_motorcycle_masks",
]

MOTORCYCLE_MASKS = Path(__file__).parents[1] / "data" / "motorcycle_masks.json"

# From the docstring of skimage.data.stereo_motorcycle: the Middlebury
# calibration divided by 4 to match the 4x downsampled images. The
# "principal point dx" it lists is doffs, the right camera's cx minus the
# left one's.
MOTORCYCLE_CALIBRATION = {
    "fx": 994.978,
    "fy": 994.978,
    "cx": 311.193,
    "cy": 254.877,
    "baseline_mm": 193.001,
    "doffs": 31.086,
}

# Half the row distance of the central difference that measures slope, in
# px: wide enough to average the ground truth's sub-pixel steps.
_SLOPE_STEP = 3
# Range of the scores given to the accepted masks and to the one mask meant
# to fail the paper's s_k > 0.7 filter.
_HIGH_SCORES = (0.75, 0.98)
_LOW_SCORES = (0.45, 0.65)


def read_motorcycle() -> dict[str, Any]:
    """Load the Motorcycle stereo pair, its ground truth and calibration.

    Returns
    -------
    data : dict
        ``left``, ``right``: (500, 741, 3) uint8 RGB rectified images;
        ``gt_disparity``: (500, 741) float32 ground-truth disparity of the
        left image in px, NaN where unknown (the file stores ``inf``);
        ``calibration``: a fresh copy of :data:`MOTORCYCLE_CALIBRATION`
        (keys ``fx, fy, cx, cy, baseline_mm, doffs``).

    Notes
    -----
    The images are the Middlebury 2014 [Sch14]_ Motorcycle scene downsampled
    4x by ``skimage.transform.downscale_local_mean``; the calibration is the
    original one divided by 4. Depth follows
    :math:`Z = f B / (d + d_\\mathrm{offs})`.

    References
    ----------
    .. [Sch14] D. Scharstein et al., "High-resolution stereo datasets with
       subpixel-accurate ground truth", GCPR 2014.
    """
    left, right, disparity = skimage.data.stereo_motorcycle()
    disparity = np.asarray(disparity, dtype=np.float32)
    return {
        "left": left,
        "right": right,
        "gt_disparity": np.where(np.isfinite(disparity), disparity, np.float32(np.nan)),
        "calibration": dict(MOTORCYCLE_CALIBRATION),
    }


def _upright_smooth(disparity: np.ndarray, *, jump_px: float, max_slope: float) -> np.ndarray:
    """Pixels of upright surfaces away from depth jumps and missing data."""
    valid = np.isfinite(disparity)
    step = _SLOPE_STEP
    # Rows without both neighbours, and NaN slopes, fail the comparison below.
    slope = np.full(disparity.shape, np.inf, dtype=np.float32)
    slope[step:-step] = np.abs(disparity[2 * step :] - disparity[: -2 * step]) / (2 * step)
    # A missing neighbour makes the 3x3 range infinite, so holes count as jumps.
    high = ndi.maximum_filter(np.where(valid, disparity, np.inf), size=3)
    low = ndi.minimum_filter(np.where(valid, disparity, -np.inf), size=3)
    return valid & (slope < max_slope) & (high - low <= jump_px)


def derive_motorcycle_masks(
    gt_disparity: np.ndarray,
    image: np.ndarray,
    *,
    n_masks: int = 6,
    grow_px: int = 4,
    seed: int = 0,
    layer_px: float = 6.0,
    jump_px: float = 1.5,
    max_slope: float = 0.08,
    clean_px: int = 2,
    min_standout: float = 0.06,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """SAM-like instance masks with known defects, derived from ground truth.

    Parameters
    ----------
    gt_disparity : (H, W) ndarray of float
        Ground-truth disparity in px, NaN where unknown.
    image : (H, W, 3) ndarray of uint8
        The left RGB image; it sets the scores (see Notes).
    n_masks : int, optional
        Most masks returned, >= 1; fewer when the scene has fewer objects.
    grow_px : int, optional
        Outward growth of every mask in px, >= 1: the contamination these
        masks exist to carry.
    seed : int, optional
        Seed of the score draws.
    layer_px : float, optional
        Disparity width of one depth layer in px, > 0.
    jump_px : float, optional
        Disparity range in a 3x3 window above which a pixel is a depth jump.
    max_slope : float, optional
        Largest vertical disparity gradient (px per row) of an upright
        surface; the ground plane's is larger.
    clean_px : int, optional
        Radius of the opening and closing that clean each layer, >= 0.
    min_standout : float, optional
        Least fraction of an object's border ring (the pixels its growth
        adds) whose disparity is more than half a layer from the object's
        median, in (0, 1].

    Returns
    -------
    masks : (K, H, W) ndarray of bool
        K <= n_masks masks, largest core first; grown masks may overlap.
    scores : (K,) ndarray of float32
        Confidences: exactly one below 0.7, the others in [0.75, 0.98].
    truth : (K, H, W) ndarray of bool
        The objects before growth: mask k's true pixels, for evaluation.

    Notes
    -----
    The recipe, deterministic for a given ``seed``:

    1. Keep pixels of upright surfaces: valid, with vertical gradient
       :math:`|D(y+3) - D(y-3)| / 6 <` ``max_slope`` (the floor of a scene
       seen from the side has a steady positive gradient, objects about 0),
       and not at a depth jump (3x3 disparity range :math:`\\le` ``jump_px``).
    2. Cut them into depth layers :math:`\\lfloor D / \\ell \\rfloor` with
       :math:`\\ell` = ``layer_px``; clean each layer by an opening then a
       closing with a disk of radius ``clean_px`` (the closing may fill
       small holes of unknown disparity, as a segmenter would).
    3. Take the 8-connected components of every layer, largest first
       (ties by layer, then component order).
    4. Grow each by a dilation with a disk of radius ``grow_px``. A SAM
       mask overshoots object borders the same way, so a mask takes in
       pixels of the farther (or nearer) surface behind its border:
       boundary contamination, with colours of another object.
    5. Keep a grown component only if it stands out in depth, as an object
       does and a patch of wall does not: at least ``min_standout`` of the
       finite disparities its growth added differ from the component's
       median by more than ``layer_px / 2``. Stop at ``n_masks``.
    6. Score: the mask whose grown area has the largest CIELAB colour
       spread :math:`\\sqrt{\\operatorname{tr}\\Sigma_{Lab}}` (most mixed
       content, which a segmenter trusts least) scores below the paper's
       :math:`s_k > 0.7` cut. ``numpy.random.default_rng(seed)`` draws one
       score per mask from U(0.75, 0.98) in mask order, then that mask's
       replacement from U(0.45, 0.65).
    """
    if gt_disparity.ndim != 2:
        raise ValueError(f"gt_disparity must be an (H, W) array, got shape {gt_disparity.shape}")
    check_image(image, shape=gt_disparity.shape)
    n_masks = check_int(n_masks, "n_masks", minimum=1)
    grow_px = check_int(grow_px, "grow_px", minimum=1)
    seed = check_int(seed, "seed", minimum=0)
    clean_px = check_int(clean_px, "clean_px", minimum=0)
    for name, value in (("layer_px", layer_px), ("jump_px", jump_px), ("max_slope", max_slope)):
        if not (isinstance(value, (int, float)) and np.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    if not (isinstance(min_standout, (int, float)) and 0 < min_standout <= 1):
        raise ValueError(f"min_standout must be a number in (0, 1], got {min_standout!r}")

    disparity = gt_disparity.astype(np.float32)
    core = _upright_smooth(disparity, jump_px=jump_px, max_slope=max_slope)
    layer = np.floor(np.where(core, disparity, 0) / layer_px).astype(np.int64)
    clean = disk(clean_px).astype(np.uint8)
    eight = np.ones((3, 3), dtype=bool)
    candidates: list[tuple[int, int, int]] = []
    labelled: dict[int, tuple[np.ndarray, list[tuple[slice, slice]]]] = {}
    for value in np.unique(layer[core]):
        part = (core & (layer == value)).astype(np.uint8)
        part = cv2.morphologyEx(cv2.morphologyEx(part, cv2.MORPH_OPEN, clean), cv2.MORPH_CLOSE, clean)
        labels, count = ndi.label(part, structure=eight)
        areas = np.bincount(labels.ravel(), minlength=count + 1)[1:]
        labelled[int(value)] = (labels, ndi.find_objects(labels))
        candidates.extend((-int(a), int(value), i + 1) for i, a in enumerate(areas))

    grow = disk(grow_px).astype(np.uint8)
    height, width = disparity.shape
    masks = np.zeros((n_masks, height, width), dtype=bool)
    truth = np.zeros_like(masks)
    found = 0
    for _, value, label in sorted(candidates):
        if found == n_masks:
            break
        labels, boxes = labelled[value]
        rows, cols = boxes[label - 1]
        box = (
            slice(max(rows.start - grow_px, 0), min(rows.stop + grow_px, height)),
            slice(max(cols.start - grow_px, 0), min(cols.stop + grow_px, width)),
        )
        piece = labels[box] == label
        grown = cv2.dilate(piece.astype(np.uint8), grow).astype(bool)
        local = disparity[box]
        ring = local[grown & ~piece]
        ring = ring[np.isfinite(ring)]
        far = np.abs(ring - np.nanmedian(local[piece])) > layer_px / 2
        if ring.size and far.mean() >= min_standout:
            masks[found][box] = grown
            truth[found][box] = piece
            found += 1
    masks, truth = masks[:found], truth[:found]

    lab = cv2.cvtColor(image.astype(np.float32) / 255, cv2.COLOR_RGB2Lab)
    spread = np.array([np.sqrt(lab[m].var(axis=0).sum()) for m in masks])
    rng = np.random.default_rng(seed)
    scores = rng.uniform(*_HIGH_SCORES, size=len(masks))
    if len(masks):
        scores[np.argmax(spread)] = rng.uniform(*_LOW_SCORES)
    return masks, scores.astype(np.float32), truth


def write_motorcycle_masks(path: str | os.PathLike[str] = MOTORCYCLE_MASKS) -> Path:
    """Regenerate the shipped Motorcycle masks with the default recipe.

    Parameters
    ----------
    path : str or path-like, optional
        Target COCO RLE file; by default :data:`MOTORCYCLE_MASKS`.

    Returns
    -------
    path : Path
        The file written.
    """
    data = read_motorcycle()
    masks, scores, _ = derive_motorcycle_masks(data["gt_disparity"], data["left"])
    return write_coco_rle(path, masks, scores)


if __name__ == "__main__":
    print(write_motorcycle_masks())
