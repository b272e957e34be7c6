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

import numpy as np

__all__ = ["footprint_overlap", "axis_gap", "assign"]


def footprint_overlap(
    points_camera: np.ndarray, mask: np.ndarray, box: tuple[int, int, int, int], fx: float, fy: float, cx: float, cy: float, radius_px: int
) -> float:
    """IoU of the projected points' footprint (each point a disc of ``radius_px``) with a mask.

    ``mask`` is the branch's mask on its box ``(y0, x0, y1, x1)`` of the frame.
    """
    import cv2

    z = points_camera[:, 2]
    front = z > 1.0
    if not front.any() or mask.size == 0:
        return 0.0
    u = fx * points_camera[front, 0] / z[front] + cx
    v = fy * points_camera[front, 1] / z[front] + cy
    y0, x0, y1, x1 = box
    # the union of both regions, so that IoU sees the footprint's part outside the mask's box too
    r0, c0 = int(min(y0, np.floor(v.min()) - radius_px)), int(min(x0, np.floor(u.min()) - radius_px))
    r1, c1 = int(max(y1, np.ceil(v.max()) + radius_px + 1)), int(max(x1, np.ceil(u.max()) + radius_px + 1))
    if (r1 - r0) * (c1 - c0) > 64 * mask.size + 4_000_000:  # points flung far off by a wrong pose: no overlap worth a raster
        return 0.0
    drawn = np.zeros((r1 - r0, c1 - c0), np.uint8)
    rows = np.clip(np.rint(v - r0).astype(np.int64), 0, r1 - r0 - 1)
    cols = np.clip(np.rint(u - c0).astype(np.int64), 0, c1 - c0 - 1)
    drawn[rows, cols] = 1
    if radius_px > 0:
        disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius_px + 1, 2 * radius_px + 1))
        drawn = cv2.dilate(drawn, disc)
    region = np.zeros_like(drawn, dtype=bool)
    region[y0 - r0 : y1 - r0, x0 - c0 : x1 - c0] = mask
    footprint = drawn.astype(bool)
    union = np.count_nonzero(footprint | region)
    return float(np.count_nonzero(footprint & region) / union) if union else 0.0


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
    from scipy.optimize import linear_sum_assignment

    if cost.size == 0 or not admissible.any():
        return []
    big = float(cost[admissible].max()) * 10 + 1e6  # inadmissible pairs cost more than any admissible assignment
    rows, cols = linear_sum_assignment(np.where(admissible, cost, big))
    return [(int(r), int(c)) for r, c in zip(rows, cols) if admissible[r, c]]
