"""Errors against ground truth: disparity errors scored as KITTI scores them (holes filled by its
background interpolation), each branch's true instance, depth errors, contamination, recall and
connectivity, and the errors of its pruning geometry."""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import cv2
import numpy as np

from stages.geometry import _geometry as geo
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
    "support_distance",
    "true_instance",
    "truth_statistics",
]


@dataclass(frozen=True)
class TruthStatistics(JsonRecord):
    """One branch against the ground truth (see :func:`truth_statistics`); None where it cannot be told."""

    truth_id: Any
    gt_pixels: int
    gt_branch_pixels: int | None
    gt_branch_mae_mm: float | None
    gt_branch_rmse_mm: float | None
    gt_branch_median_error_mm: float | None
    gt_branch_error_sd_mm: float | None
    gt_mask_mae_mm: float | None
    gt_mask_rmse_mm: float | None
    gt_mask_median_error_mm: float | None
    gt_mask_rel_mae: float | None
    gt_mask_median_rel_error: float | None
    contamination: float | None = None
    recall: float | None = None
    skeleton_coverage: float | None = None
    branch_connected: bool | None = None
    mask_connected: bool | None = None
    thin: bool = False
    gt_width_px: float | None = None


@dataclass(frozen=True)
class GeometryErrors(JsonRecord):
    """Errors of one branch's geometry against the truth (see :func:`geometry_errors`), and the true values."""

    gt_diameter_error_mm: float | None = None
    gt_diameter_rel_error: float | None = None
    gt_diameter_fit_error_mm: float | None = None
    gt_diameter_width_error_mm: float | None = None
    gt_support_distance_error_mm: float | None = None
    gt_support_distance_offset_mm: float | None = None
    gt_support_distance_rel_error: float | None = None
    gt_silhouette_distance_error_mm: float | None = None
    gt_silhouette_distance_rel_error: float | None = None
    gt_axis_distance_error_mm: float | None = None
    gt_axis_angle_deg: float | None = None
    gt_cut_point_error_mm: float | None = None
    gt_cut_point_mm: list[float] | None = None
    gt_diameter_mm: float | None = None
    gt_support_distance_mm: float | None = None
    gt_silhouette_distance_mm: float | None = None
    gt_axis_distance_mm: float | None = None


def _pieces(mask: np.ndarray, min_fraction: float = 0.01, *, on: np.ndarray | None = None) -> int:
    """Connected pieces (8-connected) of at least ``min_fraction`` of the largest (specks do not count); with
    ``on``, only the pieces that hold at least that many pixels of ``on`` (the true branch's)."""
    if not mask.any():
        return 0
    _, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    areas = stats[1:, cv2.CC_STAT_AREA]
    least = min_fraction * areas.max()
    big = areas >= least
    if on is not None:
        big &= np.bincount(labels[on & mask], minlength=areas.size + 1)[1:] >= least
    return int(big.sum())


def skeleton_coverage(mask: np.ndarray, true_mask: np.ndarray, *, tolerance_px: int = 2) -> float | None:
    """Fraction of the true mask's Lee skeleton within ``tolerance_px`` of ``mask``."""
    from stages.masks._erosion import lee_skeleton  # lazy, for start-up: stages.masks._erosion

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
        found = segments.box(int(where[0]))  # type: ignore[union-attr]  # where is empty without segments
        if found is None:
            return -1
        box = found
        mask = segments.masks[where[0]][box.slices]  # type: ignore[union-attr]  # where is empty without segments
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
    from stages.metrics import _kernels  # lazy, for start-up: numba

    filled = np.empty(values.shape, dtype=np.float32)
    _kernels.fill_rows(np.ascontiguousarray(values, dtype=np.float32), filled)
    return filled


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


def _disparity_scores(error: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    return {
        "epe_px": float(error.mean()),
        "bad1": float((error > 1).mean()),
        "bad2": float((error > 2).mean()),
        "bad3": float((error > 3).mean()),
        "d1": float(((error > 3) & (error > 0.05 * truth)).mean()),
    }


def disparity_errors(
    disparity: np.ndarray, truth: np.ndarray, where: np.ndarray | None = None, *, filled: np.ndarray | None = None
) -> dict[str, float | int | None]:
    """The standard disparity errors against a ground truth, over the pixels it knows (within ``where``).

    Two ways, as the benchmarks publish them. As KITTI scores a sparse
    result, the estimate's holes are first filled (:func:`fill_background`)
    and every pixel the truth knows is counted: ``epe_px``, the mean
    end-point error :math:`|d - d^*|`; ``bad1``/``bad2``/``bad3``, the
    shares with an error above 1, 2, 3 px (Middlebury's bad-δ); ``d1``,
    KITTI 2015's outlier rate, errors above both 3 px and 5 % of :math:`d^*`
    [Men15]_. The same with ``valid_`` in front count only the pixels the
    matcher estimated (a sparse evaluation, as Middlebury's tables of
    non-dense results), which a matcher that leaves its hard pixels
    unmatched looks better on. ``density`` is the share of the known
    pixels the matcher did estimate, ``pixels`` their number. ``filled``:
    ``fill_background(disparity)``, where the caller scores several regions
    of one map.

    References
    ----------
    .. [Men15] M. Menze and A. Geiger, "Object scene flow for autonomous
       vehicles", CVPR 2015.
    """
    names = ("epe_px", "bad1", "bad2", "bad3", "d1")
    known = np.isfinite(truth)
    if where is not None:
        known &= where
    pixels = int(known.sum())
    estimated = known & np.isfinite(disparity)
    result: dict[str, float | int | None] = {"pixels": pixels, "density": float(estimated.sum() / pixels) if pixels else None}
    if filled is not None and filled.shape != disparity.shape:
        raise ValueError(f"filled is {filled.shape}, not the disparity's {disparity.shape}: it is another map's")
    filled = fill_background(disparity) if filled is None else filled
    scored = known & np.isfinite(filled)
    if not pixels or not scored.any():
        return {**result, **dict.fromkeys(names), **dict.fromkeys(f"valid_{n}" for n in names)}
    result.update(_disparity_scores(np.abs(filled[known].astype(np.float64) - truth[known]), truth[known]))
    if estimated.any():
        valid = _disparity_scores(np.abs(disparity[estimated].astype(np.float64) - truth[estimated]), truth[estimated])
        result.update({f"valid_{n}": v for n, v in valid.items()})
    else:
        result.update(dict.fromkeys(f"valid_{n}" for n in names))
    return result


def _errors(error: np.ndarray) -> tuple[float | None, float | None, float | None, float | None]:
    """Mean absolute, root mean square, median and standard deviation of ``error`` (None without any)."""
    if not error.size:
        return None, None, None, None
    return float(np.abs(error).mean()), float(np.sqrt((error**2).mean())), float(np.median(error)), float(error.std())


def truth_statistics(
    depth: np.ndarray, mask: np.ndarray, box: Box, truth: GroundTruth, instance: int, *, coverage_tolerance_px: int = 2
) -> TruthStatistics:
    """Errors of one branch against the ground truth.

    Depth, on the branch's valid pixels where the true depth is known
    (``gt_pixels``), two ways:

    - ``gt_branch_*``, on those of them that are the true branch's
      (``gt_branch_pixels``; needs true instance masks): ``mae``, ``rmse``,
      ``median_error`` (a bias, Z - Z*: positive is too far) and
      ``error_sd``, the spread σ(Z - Z*) of the error: the depth's noise,
      which σ_Z is not (σ_Z holds the branch's own depth extent, its
      obliqueness, as well). These measure depth quality alone.
    - ``gt_mask_*`` on all of them: a contaminating pixel counts with the
      true depth of the other surface it shows (sky has none and is left
      out), so these measure which pixels were kept as much as their depth;
      also as fractions of Z* (``rel_mae``, ``median_rel_error``).

    Masks: ``contamination``, the fraction of mask pixels that are not the
    instance's true pixels; ``recall``, the fraction of the instance's true
    pixels in the mask; ``skeleton_coverage``, the fraction of the true
    mask's centreline (Lee skeleton) within ``coverage_tolerance_px`` of the
    mask. ``branch_connected``: the branch is kept whole: skeleton coverage
    >= 0.8 and the mask's pieces on the branch (8-connected pieces holding
    true-branch pixels; specks under 1% of the largest ignored) no more
    than the true mask has (one, unless an occluder cuts it); islands off
    the branch are contamination, not a break. ``mask_connected``: the same
    with every piece of the mask counted, islands too. Without true
    instance masks (a depth truth only) the branch and mask figures are
    null; ``truth_id`` is the id of the matched true instance (null: none).
    ``thin`` and ``gt_width_px`` are the instance's, as the truth gives them.
    """
    y0, x0, y1, x1 = box.y0, box.x0, box.y1, box.x1
    true_depth = truth.depth_mm[box.slices]
    valid = mask & np.isfinite(depth) & np.isfinite(true_depth)
    error = (depth[valid] - true_depth[valid]).astype(np.float64)
    relative = error / true_depth[valid]
    branch = truth.branches[instance] if instance >= 0 else {}
    mask_mae, mask_rmse, mask_median, _ = _errors(error)
    stats = TruthStatistics(
        truth_id=branch.get("id", instance) if instance >= 0 else None,
        gt_pixels=int(valid.sum()),
        gt_branch_pixels=None,
        gt_branch_mae_mm=None,
        gt_branch_rmse_mm=None,
        gt_branch_median_error_mm=None,
        gt_branch_error_sd_mm=None,
        gt_mask_mae_mm=mask_mae,
        gt_mask_rmse_mm=mask_rmse,
        gt_mask_median_error_mm=mask_median,
        gt_mask_rel_mae=float(np.abs(relative).mean()) if error.size else None,
        gt_mask_median_rel_error=float(np.median(relative)) if error.size else None,
        thin=bool(branch.get("thin", False)),
        gt_width_px=branch.get("width_px"),
    )
    if not len(truth.instance_masks):
        return stats
    true_mask = truth.instance_masks[instance] if instance >= 0 else np.zeros(truth.depth_mm.shape, bool)
    inside = true_mask[box.slices] & mask
    on_branch = inside[valid]
    branch_mae, branch_rmse, branch_median, branch_sd = _errors(error[on_branch])
    pixels = int(mask.sum())
    coverage = None
    whole = kept = False
    own = truth.instance_box(instance) if instance >= 0 else None
    if own is not None:
        r0, r1 = min(own.y0, y0), max(own.y1, y1)
        c0, c1 = min(own.x0, x0), max(own.x1, x1)
        placed = np.zeros((r1 - r0, c1 - c0), bool)
        placed[y0 - r0 : y1 - r0, x0 - c0 : x1 - c0] = mask
        true_crop = true_mask[r0:r1, c0:c1]
        coverage = skeleton_coverage(placed, true_crop, tolerance_px=coverage_tolerance_px)
        if coverage is not None and coverage >= 0.8:
            allowed = max(1, _pieces(true_crop))
            kept = _pieces(placed, on=true_crop) <= allowed
            whole = _pieces(placed) <= allowed
    return replace(
        stats,
        gt_branch_pixels=int(on_branch.sum()),
        gt_branch_mae_mm=branch_mae,
        gt_branch_rmse_mm=branch_rmse,
        gt_branch_median_error_mm=branch_median,
        gt_branch_error_sd_mm=branch_sd,
        contamination=float(1.0 - inside.sum() / pixels) if pixels else None,
        recall=float(inside.sum() / true_mask[own.slices].sum()) if own is not None else None,
        skeleton_coverage=coverage,
        branch_connected=bool(kept),
        mask_connected=bool(whole),
    )


def support_distance(depth: np.ndarray, mask: np.ndarray, box: Box, truth: GroundTruth) -> float | None:
    """The true distance from the camera over a branch's own support: the median of |P*| over the mask's
    pixels with a valid depth estimate and a known true depth, P* each pixel's true point (None: no such
    pixel, or no calibration)."""
    c = truth.calibration
    if c is None:
        return None
    true_depth = truth.depth_mm[box.slices]
    rows, cols = np.nonzero(mask & np.isfinite(depth) & np.isfinite(true_depth))
    if rows.size == 0:
        return None
    z = true_depth[rows, cols].astype(np.float64)
    u, v = cols + box.x0, rows + box.y0
    return float(np.median(np.sqrt(((u - c.cx) * z / c.fx) ** 2 + ((v - c.cy) * z / c.fy) ** 2 + z**2)))


def line_distance(point: np.ndarray, ends: Any) -> float:
    """Distance from ``point`` to the line through the two points ``ends``."""
    a, b = (np.asarray(e, np.float64) for e in ends)
    direction = (b - a) / max(float(np.linalg.norm(b - a)), 1e-12)
    return float(np.linalg.norm(np.cross(point - a, direction)))


def geometry_errors(
    record: BranchRecord | None,
    truth: GroundTruth,
    instance: int,
    *,
    support: tuple[np.ndarray, np.ndarray, Box] | None = None,
    shown: tuple[np.ndarray, Box] | None = None,
) -> GeometryErrors:
    """Errors of one branch's geometry against the truth (:func:`stages.geometry._geometry.true_geometry`).

    ``gt_diameter_error_mm`` = |diameter - true|, likewise for each
    diameter estimate, with ``*_rel_error`` as fractions of the truth; the
    true diameter is over the part of the branch ``shown`` (the mask the
    width was measured on) shows.
    Distance, two truths: ``gt_support_distance_*`` against the true
    distance over the estimate's own pixels (``support``: the branch's depth
    crop, mask crop and box; :func:`support_distance`), which judges the
    measurement of the pixels kept (``offset``: estimate - truth, signed);
    ``gt_silhouette_distance_*`` against the median over the branch's whole
    visible silhouette, which a mask that keeps the branch's core (nearer
    or farther than its average) misses by the difference however well it
    measures. ``gt_axis_distance_error_mm``: the distance to the axis
    against the true one (to the nearest visible axis point);
    ``gt_axis_angle_deg``: the angle between the axes;
    ``gt_cut_point_error_mm``: how far the fitted axis line passes from
    the true axis where a pruner cuts, its visible point nearest the
    trunk end (the branch's base), a 3-D target no mask choice moves.
    Null where the scene has no branch geometry or the branch was not
    measured.
    """
    branch = truth.branches[instance] if instance >= 0 else {}
    if record is None or "axis_points_mm" not in branch or truth.calibration is None:
        return GeometryErrors()
    c = truth.calibration
    true = geo.true_geometry(
        branch["axis_points_mm"],
        branch["radii_mm"],
        truth.instance_masks[instance],
        truth.depth_mm,
        c.fx,
        c.fy,
        c.cx,
        c.cy,
        shown=shown,
        box=truth.instance_box(instance),
    )
    if true is None:
        return GeometryErrors()

    def off(value: Any, reference: float | None) -> float | None:
        return None if value is None or reference is None else abs(float(value) - reference)

    def relative(error: float | None, reference: float | None) -> float | None:
        return None if error is None or not reference else error / reference

    diameter = off(record.diameter_mm, true["diameter_mm"])
    silhouette = off(record.distance_mm, true["distance_mm"])
    own = support_distance(*support, truth) if support is not None else None
    supported = off(record.distance_mm, own)
    return GeometryErrors(
        gt_diameter_error_mm=diameter,
        gt_diameter_rel_error=relative(diameter, true["diameter_mm"]),
        gt_diameter_fit_error_mm=off(record.diameter_fit_mm, true["diameter_mm"]),
        gt_diameter_width_error_mm=off(record.diameter_width_mm, true["diameter_mm"]),
        gt_support_distance_error_mm=supported,
        gt_support_distance_offset_mm=None if supported is None else float(record.distance_mm) - own,  # type: ignore[operator,arg-type]  # own is not None where supported is not
        gt_support_distance_rel_error=relative(supported, own),
        gt_silhouette_distance_error_mm=silhouette,
        gt_silhouette_distance_rel_error=relative(silhouette, true["distance_mm"]),
        gt_axis_distance_error_mm=off(record.axis_distance_mm, true["axis_distance_mm"]),
        gt_axis_angle_deg=(
            None if record.axis_direction is None else geo.axis_angle_deg(np.asarray(record.axis_direction), true["axis_direction"])
        ),
        gt_cut_point_error_mm=None if record.axis_endpoints_mm is None else line_distance(true["cut_point_mm"], record.axis_endpoints_mm),
        gt_diameter_mm=true["diameter_mm"],
        gt_support_distance_mm=own,
        gt_silhouette_distance_mm=true["distance_mm"],
        gt_axis_distance_mm=true["axis_distance_mm"],
        gt_cut_point_mm=[float(v) for v in true["cut_point_mm"]],
    )
