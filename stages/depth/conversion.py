"""Depth by triangulation, and per-branch depth maps Z_k = Z ⊙ M_k."""

from __future__ import annotations

import numpy as np
from pydantic import Field

from dagpipe import Config, stage
from dagpipe.errors import InputError
from stages.masks._crops import mask_bbox
from stages.types import (
    BranchDepths,
    Calibration,
    Depth,
    Disparity,
    MaskSet,
    StereoPair,
)


def disparity_to_depth(disparity: np.ndarray, calibration: Calibration, *, min_disparity: float = 0.0) -> np.ndarray:
    """Depth from disparity, Eq. (1) of [Lin26]_ with Middlebury's offset.

    .. math:: Z = \\frac{f_x B}{d + d_\\mathrm{offs}}

    in millimetres (B in mm). Pixels whose disparity is NaN or not above
    ``min_disparity`` are invalid (NaN): they would put points at or beyond
    infinity.
    """
    d = np.asarray(disparity, dtype=np.float32)
    valid = np.isfinite(d) & (d > min_disparity) & (d + calibration.doffs > 0)
    depth = np.full(d.shape, np.nan, dtype=np.float32)
    depth[valid] = np.float32(calibration.fx * calibration.baseline_mm) / (d[valid] + np.float32(calibration.doffs))
    return depth


class DepthConfig(Config):
    min_disparity: float = Field(0.0, ge=0.0, description="disparities not above this are invalid (px)")


@stage("depth", outputs={"depth": Depth})
def depth(config: DepthConfig, disparity: Disparity, stereo: StereoPair) -> Depth:
    """Z = fx·B/(d + doffs) in mm; NaN where d is not above ``min_disparity``.

    A disparity map without a single valid pixel is an input error: the
    pair is not a rectified stereo pair of one scene (or left and right are
    swapped, or ``num_disparities`` is far too small).
    """
    values = disparity_to_depth(disparity.values, stereo.calibration, min_disparity=config.min_disparity)
    if values.size and not np.isfinite(values).any():
        raise InputError(
            "the disparity map has no valid pixel: check that left and right form a rectified pair of "
            "one scene (not swapped) and that the disparity range covers the scene",
            field="disparity",
        )
    return Depth(values)


class BranchDepthConfig(Config):
    pass


def branch_crops(depth: np.ndarray, masks: MaskSet) -> BranchDepths:
    """Cut each mask's bounding box out of ``depth``; NaN outside the mask."""
    boxes, crops, depths = [], [], []
    for mask in masks.masks:
        box = mask_bbox(mask)
        if box is None:
            boxes.append((0, 0, 0, 0))
            crops.append(np.zeros((0, 0), dtype=bool))
            depths.append(np.zeros((0, 0), dtype=np.float32))
            continue
        rows, cols = box
        crop = mask[rows, cols]
        boxes.append((rows.start, cols.start, rows.stop, cols.stop))
        crops.append(crop)
        depths.append(np.where(crop, depth[rows, cols], np.float32(np.nan)).astype(np.float32))
    return BranchDepths(
        ids=masks.ids.astype(np.int32),
        boxes=np.asarray(boxes, dtype=np.int32).reshape(-1, 4),
        masks=tuple(crops),
        depths=tuple(depths),
        shape=tuple(int(s) for s in depth.shape),
    )


@stage("branch_depth", outputs={"branch_depths": BranchDepths})
def branch_depth(config: BranchDepthConfig, depth: Depth, masks: MaskSet) -> BranchDepths:
    """Per-branch depth maps Z_k = Z ⊙ M_k on each mask's bounding-box crop."""
    if masks.masks.shape[1:] != depth.values.shape:
        raise InputError(
            f"the masks are {masks.masks.shape[2]}x{masks.masks.shape[1]} px but the depth map is "
            f"{depth.values.shape[1]}x{depth.values.shape[0]} px; masks must be at the image resolution",
            field="masks",
        )
    return branch_crops(depth.values, masks)
