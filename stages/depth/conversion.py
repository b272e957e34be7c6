"""Depth by triangulation, and per-branch depth maps Z_k = Z ⊙ M_k."""

from __future__ import annotations

import logging

import numpy as np
from pydantic import Field

from dagpipe import Config, stage
from dagpipe.errors import InputError
from stages._config import Fraction
from stages._validate import check_size
from stages.masks._crops import mask_bbox
from stages.types import (
    BranchDepths,
    Calibration,
    Depth,
    Disparity,
    MaskSet,
    StereoPair,
)

log = logging.getLogger(__name__)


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
    warn_no_depth: Fraction = Field(
        0.5, description="warn when more than this share of a mask has no depth (its statistics rest on the rest, or are null)"
    )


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
        shape=tuple(int(s) for s in depth.shape),  # type: ignore[arg-type]  # a depth map is 2-D
    )


def unmatched_band(depth: np.ndarray) -> int:
    """Columns at the frame's left without a single depth: where a block matcher's search leaves no match."""
    valid_columns = np.flatnonzero(np.isfinite(depth).any(axis=0))
    return int(valid_columns[0]) if valid_columns.size else depth.shape[1]


def _warn_missing_depth(branches: BranchDepths, depth: np.ndarray, share: float) -> None:
    """Say which masks lie mostly where there is no depth, and why: their metrics would be null or thin silently."""
    band = None
    for k, (mask, values) in enumerate(zip(branches.masks, branches.depths)):
        pixels = int(mask.sum())
        valid = int(np.isfinite(values[mask]).sum()) if pixels else 0
        if not pixels or 1 - valid / pixels <= share:
            continue
        band = unmatched_band(depth) if band is None else band
        box = branches.box(k)
        cols = np.nonzero(mask)[1] + box.x0
        in_band = int((cols < band).sum())
        if in_band > 0.5 * (pixels - valid):
            cause = (
                f"it lies in the left {band} px, where the matcher found no match (a block matcher searching "
                "that many disparities cannot match there); lower num_disparities (or give the scene's nearest "
                "depth, min_depth_mm), or leave that band out"
            )
        else:
            cause = "the matcher found no match there (occlusion, sky, or a search range the scene does not fit); check the disparity map"
        then = "its statistics and geometry are null" if valid == 0 else f"its statistics rest on {valid} px"
        log.warning(
            "mask %d: %.0f%% of its %d px have no depth: %s; %s", int(branches.ids[k]), 100 * (1 - valid / pixels), pixels, then, cause
        )


@stage("branch_depth", outputs={"branch_depths": BranchDepths})
def branch_depth(config: BranchDepthConfig, depth: Depth, masks: MaskSet) -> BranchDepths:
    """Per-branch depth maps Z_k = Z ⊙ M_k on each mask's bounding-box crop.

    Warns of every mask with no depth on more than ``warn_no_depth`` of its
    pixels, saying whether they lie in the matcher's unmatched left band.
    """
    check_size(
        masks.masks.shape,
        depth.values.shape,
        what="the masks are",
        against="the depth map is",
        field="masks",
        fix="; masks must be at the image resolution",
    )
    branches = branch_crops(depth.values, masks)
    _warn_missing_depth(branches, depth.values, config.warn_no_depth)
    return branches
