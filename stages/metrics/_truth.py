"""Errors against ground truth: disparity errors scored as KITTI scores them (holes filled by its
background interpolation), each branch's true instance, depth errors, contamination, recall and
connectivity, and the errors of its pruning geometry."""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import cv2
import numpy as np

from stages.types import (
    Box,
    BranchRecord,
    GroundTruth,
    JsonRecord,
    MaskSet,
    SceneTruth,
)

__all__ = [
    "GeometryErrors",
    "TruthStatistics",
    "disparity_errors",
    "fill_background",
    "geometry_errors",
    "skeleton_coverage",
    "true_instance",
    "truth_statistics",
]


@dataclass(frozen=True)
class TruthStatistics(JsonRecord):
    """One branch against the ground truth (see :func:`truth_statistics`); None where it cannot be told."""

    truth_id: Any
    gt_pixels: int
    gt_mae_mm: float | None
    gt_rmse_mm: float | None
    gt_median_error_mm: float | None
    gt_rel_mae: float | None
    gt_median_rel_error: float | None
    contamination: float | None = None
    recall: float | None = None
    skeleton_coverage: float | None = None
    connected: bool | None = None
    thin: bool = False
    gt_width_px: float | None = None


@dataclass(frozen=True)
class GeometryErrors(JsonRecord):
    """Errors of one branch's geometry against the truth (see :func:`geometry_errors`), and the true values."""

    gt_diameter_error_mm: float | None = None
    gt_diameter_rel_error: float | None = None
    gt_diameter_fit_error_mm: float | None = None
    gt_diameter_width_error_mm: float | None = None
    gt_distance_error_mm: float | None = None
    gt_distance_rel_error: float | None = None
    gt_axis_distance_error_mm: float | None = None
    gt_axis_angle_deg: float | None = None
    gt_diameter_mm: float | None = None
    gt_distance_mm: float | None = None
    gt_axis_distance_mm: float | None = None


def _pieces(mask: np.ndarray, min_fraction: float = 0.01) -> int:
    """Connected pieces of at least ``min_fraction`` of the largest (specks do not count)."""
    if not mask.any():
        return 0
    _, _, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    areas = stats[1:, cv2.CC_STAT_AREA]
    return int((areas >= min_fraction * areas.max()).sum())


def skeleton_coverage(mask: np.ndarray, true_mask: np.ndarray, *, tolerance_px: int = 2) -> float | None:
    """Fraction of the true mask's Lee skeleton within ``tolerance_px`` of ``mask``."""
    from stages.masks._erosion import lee_skeleton

    skeleton = lee_skeleton(true_mask).astype(bool)
    if not skeleton.any():
        return None
    size = 2 * tolerance_px + 1
    near = cv2.dilate(mask.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size))).astype(bool)
    return float((near & skeleton).sum() / skeleton.sum())


def true_instance(
    truth: GroundTruth, branch_id: int, mask: np.ndarray, box: Box, *, segments: MaskSet | None = None, min_share: float
) -> int:
    """The true instance a branch shows (-1: none, a spurious mask).

    The branch is judged by its mask as the segmenter gave it (the mask of
    its id in ``segments``, when given), since refinement may leave too
    little of it to judge. A scene's own proposal is the instance it
    imitates. Any other mask (a user's, SAM's, or any mask against truth
    read from files) is matched by overlap: it shows the instance holding
    the largest part of it, when that part is at least ``min_share`` of it.
    """
    where = np.flatnonzero(segments.ids == branch_id) if segments is not None else np.zeros(0, int)
    if where.size:
        found = segments.box(int(where[0]))
        if found is None:
            return -1
        box = found
        mask = segments.masks[where[0]][box.slices]
    if not mask.any():
        return -1
    if isinstance(truth, SceneTruth):
        own = np.flatnonzero(truth.proposals.ids == branch_id)
        if own.size and not (mask & ~truth.proposals.masks[own[0]][box.slices]).any():
            return int(truth.proposal_instance[own[0]])
    if not len(truth.instance_masks):
        return -1
    overlap = truth.instance_masks[(slice(None), *box.slices)][:, mask].sum(axis=1)
    best = int(overlap.argmax())
    return best if overlap[best] > 0 and overlap[best] >= min_share * mask.sum() else -1


def _fill_rows(values: np.ndarray) -> np.ndarray:
    """Each run of NaN in a row: the smaller of its two neighbours, or the one it has at a row's end."""
    height, width = values.shape
    flat = values.reshape(-1)
    valid = np.isfinite(flat)
    size = flat.size
    # one pass over the flattened frame: numpy accumulates along a row's axis element by element, ten times slower
    position = np.arange(size, dtype=np.int32 if size < 2**31 - 1 else np.int64)
    before = np.maximum.accumulate(np.where(valid, position, -1))
    after = np.minimum.accumulate(np.where(valid, position, size)[::-1])[::-1]
    row_start = position - position % width
    left = np.where(before >= row_start, flat[np.maximum(before, 0)], np.nan)
    right = np.where(after < row_start + width, flat[np.minimum(after, size - 1)], np.nan)
    return np.where(valid, flat, np.fmin(left, right)).reshape(height, width)  # fmin ignores the side a row's end lacks


def fill_background(disparity: np.ndarray) -> np.ndarray:
    """Fill the holes of a disparity map as KITTI's evaluation does before it scores a sparse result.

    Row by row, a run of missing pixels between two estimates takes the
    smaller of them (the background's disparity), and the runs at the two
    ends of a row take the nearest estimate (the KITTI 2015 development
    kit's background interpolation [Men15]_); rows without any estimate are
    then filled the same way down the columns. A map without a single
    estimate is returned as it is.
    """
    values = np.asarray(disparity, dtype=np.float32)
    if not np.isfinite(values).any():
        return values.copy()
    filled = _fill_rows(values)
    return _fill_rows(filled.T).T if np.isnan(filled).any() else filled


def disparity_errors(disparity: np.ndarray, truth: np.ndarray, where: np.ndarray | None = None) -> dict[str, float | int | None]:
    """The standard disparity errors against a ground truth, over the pixels it knows (within ``where``).

    As KITTI scores a sparse result, the estimate's holes are first filled
    (:func:`fill_background`) and every pixel the truth knows is counted:
    ``epe_px``, the mean end-point error :math:`|d - d^*|`;
    ``bad1``/``bad2``/``bad3``, the shares with an error above 1, 2, 3 px
    (Middlebury's bad-δ); ``d1``, KITTI 2015's outlier rate, errors above
    both 3 px and 5 % of :math:`d^*` [Men15]_. ``density`` is the share of
    those pixels the matcher did estimate, ``pixels`` their number.

    References
    ----------
    .. [Men15] M. Menze and A. Geiger, "Object scene flow for autonomous
       vehicles", CVPR 2015.
    """
    known = np.isfinite(truth)
    if where is not None:
        known &= where
    pixels = int(known.sum())
    result: dict[str, float | int | None] = {"pixels": pixels, "density": float((known & np.isfinite(disparity)).sum() / pixels) if pixels else None}
    filled = fill_background(disparity)
    scored = known & np.isfinite(filled)
    if not pixels or not scored.any():
        return {**result, **dict.fromkeys(("epe_px", "bad1", "bad2", "bad3", "d1"))}
    error = np.abs(filled[known].astype(np.float64) - truth[known])
    return {
        **result,
        "epe_px": float(error.mean()),
        "bad1": float((error > 1).mean()),
        "bad2": float((error > 2).mean()),
        "bad3": float((error > 3).mean()),
        "d1": float(((error > 3) & (error > 0.05 * truth[known])).mean()),
    }


def truth_statistics(depth: np.ndarray, mask: np.ndarray, box: Box, truth: GroundTruth, instance: int) -> TruthStatistics:
    """Errors of one branch against the ground truth.

    ``gt_mae_mm`` / ``gt_rmse_mm``: |Z - Z_true| over the branch's valid
    pixels where the true depth is known (a contaminating pixel of another
    surface counts with that surface's true depth; sky has none and is
    left out); ``gt_median_error_mm``: the median of Z - Z_true (a bias:
    positive is too far); ``gt_rel_mae`` and ``gt_median_rel_error`` the
    same as fractions of Z_true. ``contamination``: fraction of mask pixels that are not the
    instance's true pixels. ``recall``: fraction of the instance's true
    pixels in the mask. ``skeleton_coverage``: fraction of the true mask's
    centreline (Lee skeleton) within 2 px of the mask. ``connected``: the
    branch is kept whole: skeleton coverage >= 0.8 and no more pieces
    (8-connected, specks under 1% of the largest ignored) than the true
    mask has (one, unless an occluder cuts it). Without true instance
    masks (a depth truth only) these four are null; ``truth_id`` is the
    id of the matched true instance (null: none). ``thin`` and
    ``gt_width_px`` are the instance's, as the truth gives them.
    """
    y0, x0, y1, x1 = box.y0, box.x0, box.y1, box.x1
    true_depth = truth.depth_mm[box.slices]
    valid = mask & np.isfinite(depth) & np.isfinite(true_depth)
    error = (depth[valid] - true_depth[valid]).astype(np.float64)
    relative = error / true_depth[valid]
    branch = truth.branches[instance] if instance >= 0 else {}
    stats = TruthStatistics(
        truth_id=branch.get("id", instance) if instance >= 0 else None,
        gt_pixels=int(valid.sum()),
        gt_mae_mm=float(np.abs(error).mean()) if error.size else None,
        gt_rmse_mm=float(np.sqrt((error**2).mean())) if error.size else None,
        gt_median_error_mm=float(np.median(error)) if error.size else None,
        gt_rel_mae=float(np.abs(relative).mean()) if error.size else None,
        gt_median_rel_error=float(np.median(relative)) if error.size else None,
        thin=bool(branch.get("thin", False)),
        gt_width_px=branch.get("width_px"),
    )
    if not len(truth.instance_masks):
        return stats
    true_mask = truth.instance_masks[instance] if instance >= 0 else np.zeros(truth.depth_mm.shape, bool)
    inside = true_mask[box.slices] & mask
    pixels = int(mask.sum())
    coverage = None
    if true_mask.any():
        rows, cols = np.flatnonzero(true_mask.any(axis=1)), np.flatnonzero(true_mask.any(axis=0))
        r0, r1 = min(rows[0], y0), max(rows[-1] + 1, y1)
        c0, c1 = min(cols[0], x0), max(cols[-1] + 1, x1)
        placed = np.zeros((r1 - r0, c1 - c0), bool)
        placed[y0 - r0 : y1 - r0, x0 - c0 : x1 - c0] = mask
        true_crop = true_mask[r0:r1, c0:c1]
        coverage = skeleton_coverage(placed, true_crop)
        connected = coverage is not None and coverage >= 0.8 and _pieces(placed) <= max(1, _pieces(true_crop))
    else:
        connected = False
    return replace(
        stats,
        contamination=float(1.0 - inside.sum() / pixels) if pixels else None,
        recall=float(inside.sum() / true_mask.sum()) if true_mask.any() else None,
        skeleton_coverage=coverage,
        connected=bool(connected),
    )


def geometry_errors(record: BranchRecord | None, truth: GroundTruth, instance: int) -> GeometryErrors:
    """Errors of one branch's geometry against the truth (:func:`stages.geometry._geometry.true_geometry`).

    ``gt_diameter_error_mm`` = |diameter - true|, likewise for the distance
    (both as a fraction of the truth too, ``*_rel_error``), for each
    diameter estimate and for the distance to the axis (the true one: to the
    nearest visible axis point); ``gt_axis_angle_deg`` is the angle between
    the axes.
    Null where the scene has no branch geometry or the branch was not
    measured.
    """
    from stages.geometry import _geometry as geo

    branch = truth.branches[instance] if instance >= 0 else {}
    if record is None or "axis_points_mm" not in branch or truth.calibration is None:
        return GeometryErrors()
    c = truth.calibration
    true = geo.true_geometry(branch["axis_points_mm"], branch["radii_mm"], truth.instance_masks[instance], truth.depth_mm, c.fx, c.fy, c.cx, c.cy)
    if true is None:
        return GeometryErrors()

    def off(value: Any, reference: float) -> float | None:
        return None if value is None else abs(float(value) - reference)

    diameter = off(record.diameter_mm, true["diameter_mm"])
    distance = off(record.distance_mm, true["distance_mm"])
    return GeometryErrors(
        gt_diameter_error_mm=diameter,
        gt_diameter_rel_error=None if diameter is None else diameter / true["diameter_mm"],
        gt_diameter_fit_error_mm=off(record.diameter_fit_mm, true["diameter_mm"]),
        gt_diameter_width_error_mm=off(record.diameter_width_mm, true["diameter_mm"]),
        gt_distance_error_mm=distance,
        gt_distance_rel_error=None if distance is None else distance / true["distance_mm"],
        gt_axis_distance_error_mm=off(record.axis_distance_mm, true["axis_distance_mm"]),
        gt_axis_angle_deg=(
            None if record.axis_direction is None else geo.axis_angle_deg(np.asarray(record.axis_direction), true["axis_direction"])
        ),
        gt_diameter_mm=true["diameter_mm"],
        gt_distance_mm=true["distance_mm"],
        gt_axis_distance_mm=true["axis_distance_mm"],
    )
