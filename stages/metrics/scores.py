"""Per-branch depth metrics: the paper's Table II, and errors against ground truth."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np
from pydantic import Field

from dagpipe import Config, stage
from stages.metrics._statistics import DepthStatistics, branch_statistics
from stages.metrics._truth import (
    GeometryErrors,
    TruthStatistics,
    disparity_errors,
    geometry_errors,
    true_instance,
    truth_statistics,
)
from stages.types import (
    TrackFusion,
    BranchDepths,
    BranchGeometry,
    BranchRecord,
    Disparity,
    GroundTruth,
    MaskSet,
    Metrics,
)

__all__ = ["BranchMetrics", "MetricsConfig", "metrics"]


log = logging.getLogger(__name__)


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
    against a ground truth, of its depth and of its geometry.
    """

    id: int
    depth: DepthStatistics
    geometry: BranchRecord | None = None
    truth: TruthStatistics | None = None
    errors: GeometryErrors | None = None

    def as_json(self) -> dict[str, Any]:
        """The flat record of ``metrics.json``: id, statistics, measurements and their reason, truth, errors."""
        record: dict[str, Any] = {"id": self.id, **self.depth.as_json()}
        if self.geometry is not None:
            record.update({f: getattr(self.geometry, f) for f in BranchRecord.MEASURES}, geometry_reason=self.geometry.reason)
        for group in (self.truth, self.errors):
            if group is not None:
                record.update(group.as_json())
        return record


class MetricsConfig(Config):
    min_width_px: float = Field(
        10.0, ge=0, description="geometry goals: median errors over branches whose true image width exceeds this"
    )
    min_truth_share: float = Field(
        0.25, gt=0, le=1, description="a mask that is not the scene's own is the true instance holding at least this share of it"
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
    values: dict[str, Any] = {}
    regions = {"": None, "_noc": truth.nonocc}
    for suffix, where in regions.items():
        if suffix and where is None:
            continue
        for name, value in disparity_errors(disparity.values, truth.disparity, where).items():
            values[f"disparity_{name}{suffix}"] = value
    return values


@stage("metrics", outputs={"metrics": Metrics})
def metrics(
    config: MetricsConfig,
    branch_depths: BranchDepths,
    truth: GroundTruth | None = None,
    geometry: BranchGeometry | None = None,
    disparity: Disparity | None = None,
    segments: MaskSet | None = None,
    fusion: TrackFusion | None = None,
) -> Metrics:
    """Per branch: id, pixels, sigma_z_mm, range_mm, median_z_mm, depth_box_mm, components; and averages.

    Averages run over branches with at least one valid depth pixel; a
    branch with none is listed with null statistics. With ground truth,
    each branch also gets its true ``instance`` (:func:`true_instance`,
    judged on the ``segments``, the segmenter's masks, when given),
    gt_mae_mm, gt_rmse_mm, gt_median_error_mm, gt_rel_mae,
    gt_median_rel_error, contamination, recall and connected, averaged as
    avg_gt_*, avg_contamination, avg_recall, plus thin_branches_connected
    (thin true branches whose mask is connected). With ground truth and
    the ``disparity``, the whole map's disparity errors
    (:func:`disparity_errors`) as ``disparity_*``, and ``disparity_*_noc``
    on the non-occluded pixels when the truth knows them. Each branch's
    record is a :class:`BranchMetrics`, written flat
    (:meth:`BranchMetrics.as_json`). With ``fusion`` (a flight's
    ``track_fusion``), each record also has its ``track`` and fused
    distance and diameter (with errors against the truth), and the frame
    its time, target track, time to contact and the truth target's raw and
    fused errors (:func:`stages.tracking._evaluation.fused_fields`).
    """
    branches = []
    for k, (depth, mask) in enumerate(zip(branch_depths.depths, branch_depths.masks)):
        branch_id = int(branch_depths.ids[k])
        record = geometry.record(branch_id) if geometry is not None else None
        measured = None if geometry is None else record or BranchRecord(branch_id, 0, reason="not measured")
        truth_stats = errors = None
        if truth is not None:
            instance = true_instance(truth, branch_id, mask, branch_depths.box(k), segments=segments, min_share=config.min_truth_share)
            truth_stats = truth_statistics(depth, mask, branch_depths.box(k), truth, instance)
            errors = geometry_errors(record, truth, instance) if geometry is not None else None
        branches.append(BranchMetrics(branch_id, branch_statistics(depth, mask), measured, truth_stats, errors))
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
            _averages(scored, "gt_mae_mm", "gt_rmse_mm", "gt_median_error_mm", "gt_rel_mae", "gt_median_rel_error", "contamination", "recall"),
            thin_branches=sum(1 for t in scored if t.thin),
            thin_branches_connected=sum(1 for t in scored if t.thin and t.connected),
        )
    judged = [b.errors for b in branches if b.errors is not None]
    if truth is not None and geometry is not None:
        wide = [b.errors for b in branches if b.errors is not None and b.truth is not None and (b.truth.gt_width_px or 0) > config.min_width_px]
        values.update(
            _averages(judged, "gt_diameter_error_mm", "gt_distance_error_mm", "gt_axis_distance_error_mm", "gt_axis_angle_deg"),
            median_gt_diameter_rel_error=_median([e.gt_diameter_rel_error for e in wide]),
            median_gt_distance_rel_error=_median([e.gt_distance_rel_error for e in wide]),
            median_gt_diameter_fit_rel_error=_median(
                [e.gt_diameter_fit_error_mm / e.gt_diameter_mm for e in wide if e.gt_diameter_fit_error_mm is not None and e.gt_diameter_mm]
            ),
        )
    if truth is not None and disparity is not None and np.isfinite(truth.disparity).any():
        values.update(_disparity_metrics(disparity, truth))
    values["branches"] = [b.as_json() for b in branches]
    if fusion is not None:
        from stages.tracking._evaluation import fused_fields

        values.update(fused_fields(values["branches"], fusion, truth.branches if truth is not None else None))
    return Metrics(values)
