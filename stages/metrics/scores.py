"""Per-branch depth metrics: the paper's Table II, and errors against ground truth."""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
from pydantic import Field

from dagpipe import Config, stage
from stages.metrics._statistics import branch_statistics
from stages.metrics._truth import (
    disparity_errors,
    geometry_errors,
    true_instance,
    truth_statistics,
)
from stages.types import (
    BranchDepths,
    BranchGeometry,
    BranchRecord,
    Disparity,
    GroundTruth,
    MaskSet,
    Metrics,
)

__all__ = ["MetricsConfig", "metrics"]


log = logging.getLogger(__name__)


def _median(values: list[Any]) -> float | None:
    kept = [v for v in values if v is not None]
    return float(np.median(kept)) if kept else None


def _mean(values: list[Any]) -> float | None:
    kept = [v for v in values if v is not None]
    return float(np.mean(kept)) if kept else None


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
    on the non-occluded pixels when the truth knows them.
    """
    branches = []
    for k, (depth, mask) in enumerate(zip(branch_depths.depths, branch_depths.masks)):
        branch = {"id": int(branch_depths.ids[k]), **branch_statistics(depth, mask)}
        record = geometry.record(branch["id"]) if geometry is not None else None
        if geometry is not None:
            branch.update({f: getattr(record, f) if record else None for f in BranchRecord.MEASURES})
            branch["geometry_reason"] = record.reason if record else "not measured"
        if truth is not None:
            instance = true_instance(
                truth, branch["id"], mask, branch_depths.box(k), segments=segments, min_share=config.min_truth_share
            )
            branch.update(truth_statistics(depth, mask, branch_depths.box(k), truth, instance))
            branch["thin"] = bool(instance >= 0 and truth.branches[instance].get("thin", False))
            branch["gt_width_px"] = truth.branches[instance].get("width_px") if instance >= 0 else None
            if geometry is not None:
                branch.update(geometry_errors(record, truth, instance))
        branches.append(branch)
    kept = [b for b in branches if b["pixels"] > 0]
    if not kept:
        log.warning("no branch has valid depth: per-branch metrics are empty")
    values: dict[str, Any] = {
        "branches_in": len(branches),
        "branches_kept": len(kept),
        "total_pixels": int(sum(b["pixels"] for b in branches)),
        "avg_sigma_z_mm": _mean([b["sigma_z_mm"] for b in branches]),
        "avg_range_mm": _mean([b["range_mm"] for b in branches]),
    }
    if truth is not None:
        values.update(
            avg_gt_mae_mm=_mean([b["gt_mae_mm"] for b in branches]),
            avg_gt_rmse_mm=_mean([b["gt_rmse_mm"] for b in branches]),
            avg_gt_median_error_mm=_mean([b["gt_median_error_mm"] for b in branches]),
            avg_gt_rel_mae=_mean([b["gt_rel_mae"] for b in branches]),
            avg_gt_median_rel_error=_mean([b["gt_median_rel_error"] for b in branches]),
            avg_contamination=_mean([b["contamination"] for b in branches]),
            avg_recall=_mean([b["recall"] for b in branches]),
            thin_branches=sum(1 for b in branches if b["thin"]),
            thin_branches_connected=sum(1 for b in branches if b["thin"] and b["connected"]),
        )
    if truth is not None and geometry is not None:
        wide = [b for b in branches if (b.get("gt_width_px") or 0) > config.min_width_px]
        values.update(
            avg_gt_diameter_error_mm=_mean([b["gt_diameter_error_mm"] for b in branches]),
            avg_gt_distance_error_mm=_mean([b["gt_distance_error_mm"] for b in branches]),
            avg_gt_axis_distance_error_mm=_mean([b["gt_axis_distance_error_mm"] for b in branches]),
            avg_gt_axis_angle_deg=_mean([b["gt_axis_angle_deg"] for b in branches]),
            median_gt_diameter_rel_error=_median([b["gt_diameter_rel_error"] for b in wide]),
            median_gt_distance_rel_error=_median([b["gt_distance_rel_error"] for b in wide]),
            median_gt_diameter_fit_rel_error=_median(
                [b["gt_diameter_fit_error_mm"] / b["gt_diameter_mm"] for b in wide if b["gt_diameter_fit_error_mm"] is not None]
            ),
        )
    if truth is not None and disparity is not None and np.isfinite(truth.disparity).any():
        values.update(_disparity_metrics(disparity, truth))
    values["branches"] = branches
    return Metrics(values)
