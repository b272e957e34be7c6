"""Per-branch depth metrics: the paper's Table II quantities."""

from __future__ import annotations

import logging
from typing import Any

import cv2
import numpy as np

from dagpipe import Config, stage

from .types import BranchDepths, Metrics

log = logging.getLogger(__name__)


def _components(mask: np.ndarray) -> int:
    if not mask.any():
        return 0
    count, _ = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    return int(count - 1)


def branch_statistics(depth: np.ndarray, mask: np.ndarray) -> dict[str, Any]:
    """Pixels, σ_Z (population standard deviation), range and median of valid depth."""
    z = depth[mask & np.isfinite(depth)].astype(np.float64)
    stats: dict[str, Any] = {"pixels": int(z.size), "mask_pixels": int(mask.sum()), "components": _components(mask)}
    if z.size:
        stats.update(sigma_z_mm=float(z.std()), range_mm=float(z.max() - z.min()), median_z_mm=float(np.median(z)))
    else:
        stats.update(sigma_z_mm=None, range_mm=None, median_z_mm=None)
    return stats


def _mean(values: list[float | None]) -> float | None:
    kept = [v for v in values if v is not None]
    return float(np.mean(kept)) if kept else None


class MetricsConfig(Config):
    pass


@stage("metrics", outputs={"metrics": Metrics})
def metrics(config: MetricsConfig, branch_depths: BranchDepths) -> Metrics:
    """Per branch: id, pixels, sigma_z_mm, range_mm, median_z_mm, components; and averages.

    Averages run over branches with at least one valid depth pixel; a
    branch with none is listed with null statistics.
    """
    branches = []
    for k, (depth, mask) in enumerate(zip(branch_depths.depths, branch_depths.masks)):
        branches.append({"id": int(branch_depths.ids[k]), **branch_statistics(depth, mask)})
    kept = [b for b in branches if b["pixels"] > 0]
    if not kept:
        log.warning("no branch has valid depth: per-branch metrics are empty")
    values = {
        "branches_in": len(branches),
        "branches_kept": len(kept),
        "total_pixels": int(sum(b["pixels"] for b in branches)),
        "avg_sigma_z_mm": _mean([b["sigma_z_mm"] for b in branches]),
        "avg_range_mm": _mean([b["range_mm"] for b in branches]),
        "branches": branches,
    }
    return Metrics(values)
