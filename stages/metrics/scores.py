"""Per-branch depth metrics: the paper's Table II, and errors against ground truth."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from pydantic import Field

from dagpipe import Config, stage
from dagpipe.errors import InputError
from stages._config import PixelLength, PixelRadius
from stages.metrics._statistics import DepthStatistics, branch_statistics
from stages.metrics._truth import (
    GeometryErrors,
    TruthStatistics,
    disparity_errors,
    fill_background,
    geometry_errors,
    true_instance,
    truth_statistics,
)
from stages.tracking._evaluation import fused_fields
from stages.types import (
    Box,
    BranchDepths,
    BranchGeometry,
    BranchQuality,
    BranchRecord,
    Disparity,
    GroundTruth,
    MaskSet,
    Metrics,
    QualityRecord,
    TrackFusion,
)

__all__ = ["BranchMetrics", "MetricsConfig", "metrics"]


log = logging.getLogger(__name__)


def _shown(segments: MaskSet | None, branch_id: int, mask: np.ndarray, box: Box) -> tuple[np.ndarray, Box]:
    """The mask a branch's width is measured on, as a crop and its box: the segmenter's (``segments``), else its own."""
    where = np.flatnonzero(segments.ids == branch_id) if segments is not None else np.zeros(0, int)
    found = segments.box(int(where[0])) if where.size and segments is not None else None
    if found is None or segments is None:
        return mask, box
    return segments.masks[int(where[0])][found.slices], found


def _median(values: list[Any]) -> float | None:
    kept = [v for v in values if v is not None]
    return float(np.median(kept)) if kept else None


def _mean(values: list[Any]) -> float | None:
    kept = [v for v in values if v is not None]
    return float(np.mean(kept)) if kept else None


def _averages(records: list[Any], *fields: str) -> dict[str, float | None]:
    """``avg_<field>``: the mean of each field over the records that have a value for it."""
    return {f"avg_{name}": _mean([getattr(r, name) for r in records]) for name in fields}


@dataclass(frozen=True)
class BranchMetrics:
    """One branch's metrics: its depth statistics, and what the graph gives beside them.

    ``geometry`` is the branch's record when the graph measures geometry (a
    record without measurements, its reason "not measured", for a branch
    the geometry stage did not see); ``truth`` and ``errors`` its scores
    against a ground truth, of its depth and of its geometry; ``quality`` its
    error estimated without truth, when the graph has ``branch_quality``.
    """

    id: int
    depth: DepthStatistics
    geometry: BranchRecord | None = None
    truth: TruthStatistics | None = None
    errors: GeometryErrors | None = None
    quality: QualityRecord | None = None

    def as_json(self) -> dict[str, Any]:
        """The flat record of ``metrics.json``: id, statistics, measurements and their reason, truth, errors."""
        record: dict[str, Any] = {"id": self.id, **self.depth.as_json()}
        if self.geometry is not None:
            record.update({f: getattr(self.geometry, f) for f in BranchRecord.MEASURES}, geometry_reason=self.geometry.reason)
        for group in (self.truth, self.errors):
            if group is not None:
                record.update(group.as_json())
        if self.quality is not None:
            record.update({k: v for k, v in self.quality.as_json().items() if k != "id"})
        return record


class MetricsConfig(Config):
    min_width_px: PixelLength = Field(
        10.0, ge=0, description="geometry goals: median errors over branches whose true image width exceeds this (px)"
    )
    min_truth_share: float = Field(
        0.25, gt=0, le=1, description="a mask that is not the scene's own is the true instance holding at least this share of it"
    )
    coverage_tolerance_px: PixelRadius = Field(
        2, ge=1, le=50, description="a true centreline pixel is covered when the mask is within this distance (px)"
    )


def right_view(disparity: np.ndarray) -> np.ndarray:
    """A left-view disparity map seen from the right camera: each pixel moved to ``x - d`` on its row, the
    nearer (larger d) winning where two land on one pixel, NaN where none does (what the left view hides)."""
    from stages.metrics import _kernels  # lazy, for start-up: numba

    out = np.full(disparity.shape, -np.inf)
    _kernels.right_view_max(np.ascontiguousarray(disparity), out)
    return np.where(np.isfinite(out), out, np.nan).astype(np.float32)


def _mean_error(estimate: np.ndarray, truth: np.ndarray) -> tuple[float, int]:
    both = np.isfinite(estimate) & np.isfinite(truth)
    return (float(np.abs(estimate[both] - truth[both]).mean()) if both.any() else math.nan), int(both.sum())


def _check_truth_view(disparity: np.ndarray, truth: np.ndarray) -> None:
    """Warn when the truth agrees far better with the estimate seen from the right camera than with the
    estimate itself: the right view's truth (Middlebury's disp1) given as the left's. Away from depth edges the
    two views' disparities nearly agree, so the errors part where the occlusion bands lie on the other side."""
    left, count = _mean_error(disparity, truth)
    right, _ = _mean_error(right_view(disparity), truth)
    if count >= 100 and left > 0.5 and right < 0.7 * left:
        log.warning(
            "the truth agrees with this disparity seen from the right camera (mean error %.2f px) far better than "
            "with the left view's (%.2f px): it looks like the right image's disparity (Middlebury's disp1); give "
            "the left view's truth (disp0), or every error against it is wrong",
            right,
            left,
        )


def _disparity_metrics(disparity: Disparity, truth: GroundTruth) -> dict[str, Any]:
    both = np.isfinite(disparity.values) & np.isfinite(truth.disparity)
    if both.any():
        relative = float(np.median(np.abs(disparity.values[both] - truth.disparity[both]) / truth.disparity[both]))
        if relative > 0.25:
            log.warning(
                "the disparity and its truth disagree on most pixels (median error %.0f%% of the truth): check that "
                "the truth holds this pair's left-view disparities at this scale (not depths, not the right view's)",
                100 * relative,
            )
        else:
            _check_truth_view(disparity.values, truth.disparity)
    values: dict[str, Any] = {}
    regions = {"": None, "_noc": truth.nonocc}
    filled = fill_background(disparity.values)
    for suffix, where in regions.items():
        if suffix and where is None:
            continue
        for name, value in disparity_errors(disparity.values, truth.disparity, where, filled=filled).items():
            values[f"disparity_{name}{suffix}"] = value
    return values


@stage("metrics", outputs={"metrics": Metrics}, pinned=("segments",), measures=True)
def metrics(
    config: MetricsConfig,
    branch_depths: BranchDepths,
    truth: GroundTruth | None = None,
    geometry: BranchGeometry | None = None,
    disparity: Disparity | None = None,
    segments: MaskSet | None = None,
    fusion: TrackFusion | None = None,
    quality: BranchQuality | None = None,
) -> Metrics:
    """Per branch: id, pixels, sigma_z_mm, range_mm, median_z_mm, depth_box_mm, components; and averages.

    Averages run over branches with at least one valid depth pixel; a
    branch with none is listed with null statistics. With ground truth,
    each branch also gets its true ``instance`` (:func:`true_instance`,
    judged on the ``segments``, the segmenter's masks, when given) and its
    errors (:func:`stages.metrics._truth.truth_statistics`): the depth
    error on its true-branch pixels (``gt_branch_mae_mm``, the headline of
    depth quality, ``gt_branch_rmse_mm``, the bias
    ``gt_branch_median_error_mm`` and the noise ``gt_branch_error_sd_mm``),
    the same over every mask pixel (``gt_mask_*``, which scores the
    selection of pixels too), contamination, recall, branch_connected and
    mask_connected, averaged as avg_*, plus thin_branches_connected (thin
    true branches kept whole) and thin_masks_connected (whose whole mask,
    islands too, is in as many pieces as the truth), and the detection:
    ``true_branches`` (instances with a visible pixel),
    ``true_branches_found`` (those some kept branch shows) and
    ``false_branches`` (kept branches that show none). With geometry, its
    errors (:func:`stages.metrics._truth.geometry_errors`): diameter,
    distance against the truth over the estimate's own pixels
    (``gt_support_distance_*``) and over the whole silhouette
    (``gt_silhouette_distance_*``), axis distance and angle, and the
    fitted axis at the cut point (``gt_cut_point_error_mm``). With ground truth and
    the ``disparity``, the whole map's disparity errors
    (:func:`disparity_errors`) as ``disparity_*``, and ``disparity_*_noc``
    on the non-occluded pixels when the truth knows them. Each branch's
    record is a :class:`BranchMetrics`, written flat
    (:meth:`BranchMetrics.as_json`). With ``fusion`` (a flight's
    ``track_fusion``), each record also has its ``track`` and fused
    distance and diameter (with errors against the truth), and the frame
    its time, target track, time to contact and the truth target's raw and
    fused errors (:func:`stages.tracking._evaluation.fused_fields`). With
    ``quality`` (``branch_quality``), each record also has its error
    estimated without truth (``est_mask_mae_mm``) and the estimate's parts,
    and the frame ``avg_est_mask_mae_mm`` and ``avg_est_matched_share``
    (over the scored branches: an unscored one warns and is left out),
    ``avg_support`` (over every branch with a mask), the disparity noise
    ``est_noise_px`` with ``est_noise_from``, and ``unscored_branches``.
    """
    if quality is not None and quality.depths_digest != branch_depths.digest():
        raise InputError(
            "the quality input scored other branch depths than these: wire branch_quality.branch_depths to the node "
            "metrics.branch_depths takes, or each branch gets another depth's score",
            field="quality",
        )
    branches = []
    for k, (depth, mask) in enumerate(zip(branch_depths.depths, branch_depths.masks)):
        branch_id = int(branch_depths.ids[k])
        record = geometry.record(branch_id) if geometry is not None else None
        measured = None if geometry is None else record or BranchRecord(branch_id, 0, reason="not measured")
        truth_stats = errors = None
        if truth is not None:
            instance = true_instance(truth, branch_id, mask, branch_depths.box(k), segments=segments, min_share=config.min_truth_share)
            box = branch_depths.box(k)
            truth_stats = truth_statistics(depth, mask, box, truth, instance, coverage_tolerance_px=config.coverage_tolerance_px)
            errors = (
                geometry_errors(record, truth, instance, support=(depth, mask, box), shown=_shown(segments, branch_id, mask, box))
                if geometry is not None
                else None
            )
        estimate = None if quality is None else quality.record(branch_id) or QualityRecord(branch_id, None, quality_reason="not scored")
        branches.append(BranchMetrics(branch_id, branch_statistics(depth, mask), measured, truth_stats, errors, estimate))
    if not any(b.depth.pixels > 0 for b in branches):
        log.warning("no branch has valid depth: per-branch metrics are empty")
    values: dict[str, Any] = {
        "branches_in": len(branches),
        "branches_kept": sum(b.depth.pixels > 0 for b in branches),
        "total_pixels": int(sum(b.depth.pixels for b in branches)),
        **_averages([b.depth for b in branches], "sigma_z_mm", "range_mm"),
    }
    scored = [b.truth for b in branches if b.truth is not None]
    if truth is not None:
        values.update(
            _averages(
                scored,
                "gt_branch_mae_mm",
                "gt_branch_rmse_mm",
                "gt_branch_median_error_mm",
                "gt_branch_error_sd_mm",
                "gt_mask_mae_mm",
                "gt_mask_rmse_mm",
                "gt_mask_median_error_mm",
                "gt_mask_rel_mae",
                "gt_mask_median_rel_error",
                "contamination",
                "recall",
            ),
            thin_branches=sum(1 for t in scored if t.thin),
            thin_branches_connected=sum(1 for t in scored if t.thin and t.branch_connected),
            thin_masks_connected=sum(1 for t in scored if t.thin and t.mask_connected),
            # detection, which per-branch scores cannot show: a true branch no kept mask shows, a kept mask of nothing
            true_branches=int(sum(bool(m.any()) for m in truth.instance_masks)),
            true_branches_found=len(
                {b.truth.truth_id for b in branches if b.truth is not None and b.truth.truth_id is not None and b.depth.pixels}
            ),
            false_branches=sum(1 for b in branches if b.truth is not None and b.truth.truth_id is None and b.depth.pixels > 0),
        )
    judged = [b.errors for b in branches if b.errors is not None]
    if truth is not None and geometry is not None:
        wide = [
            b.errors for b in branches if b.errors is not None and b.truth is not None and (b.truth.gt_width_px or 0) > config.min_width_px
        ]
        values.update(
            _averages(
                judged,
                "gt_diameter_error_mm",
                "gt_support_distance_error_mm",
                "gt_support_distance_offset_mm",
                "gt_silhouette_distance_error_mm",
                "gt_axis_distance_error_mm",
                "gt_axis_angle_deg",
                "gt_cut_point_error_mm",
            ),
            median_gt_diameter_rel_error=_median([e.gt_diameter_rel_error for e in wide]),
            median_gt_support_distance_rel_error=_median([e.gt_support_distance_rel_error for e in wide]),
            median_gt_silhouette_distance_rel_error=_median([e.gt_silhouette_distance_rel_error for e in wide]),
            median_gt_diameter_fit_rel_error=_median(
                [e.gt_diameter_fit_error_mm / e.gt_diameter_mm for e in wide if e.gt_diameter_fit_error_mm is not None and e.gt_diameter_mm]
            ),
        )
    if quality is not None:
        estimates = [b.quality for b in branches if b.quality is not None]
        values.update(
            _averages(estimates, "est_mask_mae_mm", "support", "est_matched_share"),
            est_noise_px=quality.noise_px,
            est_noise_from=quality.noise_from,
            unscored_branches=sum(1 for e in estimates if e.est_mask_mae_mm is None),
        )
    if truth is not None and disparity is not None and np.isfinite(truth.disparity).any():
        values.update(_disparity_metrics(disparity, truth))
    values["branches"] = [b.as_json() for b in branches]
    if fusion is not None:
        values.update(fused_fields(values["branches"], fusion, truth.branches if truth is not None else None))
    return Metrics(values)
