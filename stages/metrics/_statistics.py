"""A branch's depth statistics as the paper's Table II reports them: pixels, sigma_Z, range,
median, pieces, and the box-plot statistics of its Fig. 8."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from stages.types import JsonRecord

__all__ = ["DepthStatistics", "branch_statistics", "depth_box"]


@dataclass(frozen=True)
class DepthStatistics(JsonRecord):
    """A branch's valid depth as Table II reports it (mm; the depth figures None when no pixel is valid)."""

    pixels: int
    mask_pixels: int
    components: int
    sigma_z_mm: float | None
    range_mm: float | None
    median_z_mm: float | None
    depth_box_mm: dict[str, float] | None


def _components(mask: np.ndarray) -> int:
    if not mask.any():
        return 0
    count, _ = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    return int(count - 1)


def depth_box(z: np.ndarray, whisker: float = 1.5) -> dict[str, float] | None:
    """Box-plot statistics of depths ``z``: quartiles and Tukey whiskers (the furthest data within ``whisker``·IQR)."""
    z = np.asarray(z, dtype=np.float64)
    z = z[np.isfinite(z)]
    if z.size == 0:
        return None
    q1, med, q3 = np.percentile(z, [25, 50, 75])
    low, high = q1 - whisker * (q3 - q1), q3 + whisker * (q3 - q1)
    return {
        "q1": float(q1),
        "med": float(med),
        "q3": float(q3),
        "whislo": float(z[z >= low].min()),
        "whishi": float(z[z <= high].max()),
        "outliers": int(((z < low) | (z > high)).sum()),
    }


def branch_statistics(depth: np.ndarray, mask: np.ndarray) -> DepthStatistics:
    """Pixels, σ_Z (population standard deviation), range, median and box statistics of valid depth.

    ``depth_box_mm`` holds matplotlib's ``bxp`` statistics (q1, med, q3,
    whislo, whishi) plus the count of points beyond the whiskers, so a
    report can draw the paper's box plots (Fig. 8) from the metrics alone.
    """
    z = depth[mask & np.isfinite(depth)].astype(np.float64)
    sigma, spread, median = (float(z.std()), float(z.max() - z.min()), float(np.median(z))) if z.size else (None, None, None)
    return DepthStatistics(int(z.size), int(mask.sum()), _components(mask), sigma, spread, median, depth_box(z))
