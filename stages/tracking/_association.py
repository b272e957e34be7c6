"""Associating one frame's branches with the tracks of the frames before.

Three cues, each a number per (track, branch) pair:

- *warped overlap*: the track's last 3-D points, moved into this frame's
  camera with the relative pose (the identity when the frames have no
  poses), projected and drawn as a footprint; its intersection over union
  with the branch's mask ([Bew16]_ use box IoU of predicted tracks; here the
  prediction is the pose's and the region the mask);
- *axis proximity*: the distance from the branch's axis mid-point to the
  track's axis line, and the angle between the axes (3-D, world frame);
- *appearance*: the distance between mean CIELAB colours (a tie-breaker).

A pair is admissible when the overlap reaches ``min_overlap`` or the axes
are within ``gate_mm`` and ``gate_deg``; the assignment minimises the summed
cost over admissible pairs (Hungarian method, [Kuh55]_).

References
----------
.. [Bew16] A. Bewley, Z. Ge, L. Ott, F. Ramos and B. Upcroft, "Simple Online
   and Realtime Tracking", ICIP 2016.
.. [Kuh55] H. W. Kuhn, "The Hungarian method for the assignment problem",
   Naval Research Logistics Quarterly 2, 1955.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Footprint", "footprint", "axis_gap", "assign", "even_subset"]


def even_subset(points: np.ndarray, count: int) -> np.ndarray:
    """At most ``count`` rows of ``points``, evenly spaced in their order (first and last kept)."""
    if points.shape[0] <= count:
        return points
    return points[np.linspace(0, points.shape[0] - 1, count).astype(np.int64)]


@dataclass(frozen=True)
class Footprint:
    """Where a track's points land in this frame: a raster of discs at rows ``r0..``, columns ``c0..``."""

    drawn: np.ndarray  # (h, w) bool
    r0: int
    c0: int
    area: int

    def iou(self, mask: np.ndarray, box: tuple[int, int, int, int]) -> float:
        """Intersection over union with a mask given on its box ``(y0, x0, y1, x1)`` of the frame."""
        y0, x0, y1, x1 = box
        h, w = self.drawn.shape
        top, left = max(y0, self.r0), max(x0, self.c0)
        bottom, right = min(y1, self.r0 + h), min(x1, self.c0 + w)
        common = 0
        if top < bottom and left < right:
            common = int(
                np.count_nonzero(
                    self.drawn[top - self.r0 : bottom - self.r0, left - self.c0 : right - self.c0]
                    & mask[top - y0 : bottom - y0, left - x0 : right - x0]
                )
            )
        union = self.area + int(np.count_nonzero(mask)) - common
        return common / union if union else 0.0


def footprint(
    points_camera: np.ndarray, fx: float, fy: float, cx: float, cy: float, radius_px: int, shape: tuple[int, int]
) -> Footprint | None:
    """The projected points (camera coordinates, mm), each a disc of ``radius_px``, within a frame of ``shape``
    (a footprint's part outside the frame cannot meet a mask); None when no point lands in the frame."""
    import cv2  # lazy, for start-up: OpenCV

    z = points_camera[:, 2]
    front = z > 1.0
    u = fx * points_camera[front, 0] / z[front] + cx
    v = fy * points_camera[front, 1] / z[front] + cy
    inside = (u > -radius_px - 1) & (u < shape[1] + radius_px) & (v > -radius_px - 1) & (v < shape[0] + radius_px)
    u, v = u[inside], v[inside]
    if u.size == 0:
        return None
    r0, c0 = max(0, int(np.floor(v.min())) - radius_px), max(0, int(np.floor(u.min())) - radius_px)
    r1, c1 = min(shape[0], int(np.ceil(v.max())) + radius_px + 1), min(shape[1], int(np.ceil(u.max())) + radius_px + 1)
    if r1 <= r0 or c1 <= c0:
        return None
    drawn: np.ndarray = np.zeros((r1 - r0, c1 - c0), np.uint8)
    rows, cols = np.rint(v - r0).astype(np.int64), np.rint(u - c0).astype(np.int64)
    keep = (rows >= 0) & (rows < r1 - r0) & (cols >= 0) & (cols < c1 - c0)
    drawn[rows[keep], cols[keep]] = 1
    if radius_px > 0:
        drawn = cv2.dilate(drawn, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius_px + 1, 2 * radius_px + 1)))
    raster = drawn.astype(bool)
    return Footprint(raster, r0, c0, int(np.count_nonzero(raster)))


def axis_gap(axis_a: np.ndarray, axis_b: np.ndarray) -> tuple[float, float]:
    """Distance (mm) from the mid-point of segment ``axis_b`` to the line of ``axis_a``, and their angle (deg, 0-90)."""
    direction_a = axis_a[1] - axis_a[0]
    direction_b = axis_b[1] - axis_b[0]
    na, nb = np.linalg.norm(direction_a), np.linalg.norm(direction_b)
    if na == 0 or nb == 0:
        return float("inf"), 90.0
    direction_a, direction_b = direction_a / na, direction_b / nb
    offset = 0.5 * (axis_b[0] + axis_b[1]) - axis_a[0]
    gap = float(np.linalg.norm(offset - (offset @ direction_a) * direction_a))
    angle = float(np.degrees(np.arccos(min(1.0, abs(float(direction_a @ direction_b))))))
    return gap, angle


def assign(cost: np.ndarray, admissible: np.ndarray) -> list[tuple[int, int]]:
    """Pairs (row, column) of least total cost among admissible ones; rows and columns used at most once."""
    from scipy.optimize import linear_sum_assignment  # lazy, for start-up: scipy

    if cost.size == 0 or not admissible.any():
        return []
    big = float(cost[admissible].max()) * 10 + 1e6  # inadmissible pairs cost more than any admissible assignment
    rows, cols = linear_sum_assignment(np.where(admissible, cost, big))
    return [(int(r), int(c)) for r, c in zip(rows, cols) if admissible[r, c]]
