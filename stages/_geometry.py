"""Per-branch geometry for pruning: axis, length, distance and diameter, with uncertainties.

Points are in mm in the left camera frame (X right, Y down, Z forward, the
camera at the origin). A stereo camera sees the front half of a branch, so
the surface points of one cross-section lie on an arc; the cylinder fit
finds the circle of that arc, the width estimate the silhouette's width.

Standard errors of a median are given as 1.2533 · σ̂ / √n with σ̂ = 1.4826 ·
MAD (the asymptotic efficiency of the median under normal noise); where
neighbouring samples are correlated (skeleton pixels within one branch
width) ``n`` counts independent samples only, as documented per function.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

_MEDIAN_SE = 1.2533 * 1.4826


def _median_se(values: np.ndarray, n_independent: float) -> float:
    """Standard error of the median of ``values`` (see the module docstring)."""
    mad = float(np.median(np.abs(values - np.median(values))))
    return _MEDIAN_SE * mad / math.sqrt(max(n_independent, 1.0))


def _principal_direction(points: np.ndarray) -> np.ndarray:
    centred = points - points.mean(axis=0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    return _oriented(vt[0])


def _oriented(direction: np.ndarray) -> np.ndarray:
    """The unit vector with a deterministic sign: the larger of its X, Y components positive."""
    direction = direction / np.linalg.norm(direction)
    lead = 0 if abs(direction[0]) >= abs(direction[1]) else 1
    return direction if direction[lead] >= 0 else -direction


def ransac_line(points: np.ndarray, tolerance: float, rng: np.random.Generator, iterations: int = 256) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Robust 3-D line: RANSAC over point pairs, refined by PCA of the inliers.

    Returns ``(centre, direction, inliers)``: a point on the line (the
    inliers' mean), a unit direction and the inlier mask (distance to the
    line at most ``tolerance``).
    """
    n = points.shape[0]
    pairs = rng.integers(0, n, size=(iterations, 2))
    a, b = points[pairs[:, 0]], points[pairs[:, 1]]
    d = b - a
    length = np.linalg.norm(d, axis=1)
    keep = length > 1e-6
    a, d = a[keep], d[keep] / length[keep, None]
    best = np.ones(n, dtype=bool)
    if a.shape[0]:
        # distance of every point to every candidate line, in chunks to bound memory
        best_count = -1
        for start in range(0, a.shape[0], 32):
            rel = points[None, :, :] - a[start : start + 32, None, :]
            along = np.einsum("lnk,lk->ln", rel, d[start : start + 32])
            dist2 = np.einsum("lnk,lnk->ln", rel, rel) - along**2
            counts = (dist2 <= tolerance**2).sum(axis=1)
            top = int(np.argmax(counts))
            if counts[top] > best_count:
                best_count = int(counts[top])
                best = dist2[top] <= tolerance**2
    centre = points[best].mean(axis=0)
    direction = _principal_direction(points[best]) if best.sum() >= 2 else _oriented(np.array([1.0, 0.0, 0.0]))
    rel = points - centre
    dist = np.linalg.norm(rel - np.outer(rel @ direction, direction), axis=1)
    return centre, direction, dist <= tolerance


def _circles_through(p: np.ndarray, q: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centres (m, 2) and radii (m,) of the circles through three 2-D points each (NaN when collinear)."""
    ax, ay, bx, by, cx, cy = p[:, 0], p[:, 1], q[:, 0], q[:, 1], r[:, 0], r[:, 1]
    det = 2.0 * (ax * (by - cy) + bx * (cy - ay) + cx * (ay - by))
    with np.errstate(divide="ignore", invalid="ignore"):
        ux = ((ax**2 + ay**2) * (by - cy) + (bx**2 + by**2) * (cy - ay) + (cx**2 + cy**2) * (ay - by)) / det
        uy = ((ax**2 + ay**2) * (cx - bx) + (bx**2 + by**2) * (ax - cx) + (cx**2 + cy**2) * (bx - ax)) / det
    centres = np.stack([ux, uy], axis=1)
    return centres, np.hypot(ax - ux, ay - uy)


def fit_arc(
    xy: np.ndarray,
    tolerance: float,
    min_radius: float,
    max_radius: float,
    rng: np.random.Generator,
    iterations: int = 256,
) -> tuple[np.ndarray, float, np.ndarray] | None:
    """A circle through a visible arc: RANSAC over point triples, refined by Kåsa's least squares.

    ``xy[:, 1]`` grows away from the camera; only circles whose centre lies
    behind the arc (larger ``y`` than the points' median) and whose radius is
    in ``[min_radius, max_radius]`` are hypotheses. Returns ``(centre,
    radius, inliers)`` or None when no hypothesis qualifies.
    """
    n = xy.shape[0]
    if n < 3:
        return None
    picks = rng.integers(0, n, size=(iterations, 3))
    centres, radii = _circles_through(xy[picks[:, 0]], xy[picks[:, 1]], xy[picks[:, 2]])
    ok = np.isfinite(radii) & (radii >= min_radius) & (radii <= max_radius) & (centres[:, 1] > np.median(xy[:, 1]))
    if not ok.any():
        return None
    centres, radii = centres[ok], radii[ok]
    residual = np.abs(np.linalg.norm(xy[None, :, :] - centres[:, None, :], axis=2) - radii[:, None])
    counts = (residual <= tolerance).sum(axis=1)
    top = int(np.argmax(counts))
    inliers = residual[top] <= tolerance
    centre, radius = centres[top], float(radii[top])
    if inliers.sum() >= 3:
        # Kåsa: x² + y² = 2a x + 2b y + c, linear in (a, b, c)
        pts = xy[inliers]
        design = np.column_stack([2 * pts[:, 0], 2 * pts[:, 1], np.ones(pts.shape[0])])
        (a, b, c), *_ = np.linalg.lstsq(design, (pts**2).sum(axis=1), rcond=None)
        refined = math.sqrt(max(c + a * a + b * b, 0.0))
        if min_radius <= refined <= max_radius and b > np.median(xy[:, 1]):
            centre, radius = np.array([a, b]), refined
            inliers = np.abs(np.linalg.norm(xy - centre, axis=1) - radius) <= tolerance
    return centre, radius, inliers


def cylinder_fit(
    points: np.ndarray,
    *,
    line_tolerance_mm: float,
    segment_mm: float,
    tolerance_mm: float,
    max_radius_mm: float,
    min_segment_points: int,
    rng: np.random.Generator,
) -> dict[str, Any]:
    """Axis and diameter of a branch from its surface points, segment by segment.

    Points further than ``line_tolerance_mm`` from a RANSAC line through the
    cloud are dropped (depth outliers metres away); the rest are cut into
    segments of ``segment_mm`` along the line's direction (so a curved
    branch is followed piecewise); in each,
    the points are projected on the plane perpendicular to the segment's own
    direction, with the second plane axis pointing away from the camera,
    and :func:`fit_arc` finds the cross-section circle. Its radius is at
    least half the chord the points span (a visible chord cannot exceed the
    diameter) and at most ``max_radius_mm``. The diameter is twice the median
    segment radius, its uncertainty the standard error of that median over
    segments (the residual scatter of the one circle when there is one
    segment). The axis is the line through the segments' circle centres (or
    the one centre along the direction); ``axis_points_mm`` holds them.
    """
    centre, direction, near = ransac_line(points, line_tolerance_mm, rng)
    points = points[near]
    t = (points - centre) @ direction
    low, high = np.percentile(t, [1, 99])
    count = max(1, int(round((high - low) / segment_mm)))
    edges = np.linspace(low, high, count + 1)
    radii, centres, residuals = [], [], []
    for k in range(count):
        inside = (t >= edges[k]) & (t <= edges[k + 1])
        segment = points[inside]
        if segment.shape[0] < min_segment_points:
            continue
        origin = segment.mean(axis=0)
        local = _principal_direction(segment) if segment.shape[0] >= 3 else direction
        if abs(local @ direction) < 0.7:  # a segment of noise, not of the branch
            local = direction
        view = origin / np.linalg.norm(origin)
        e2 = view - (view @ local) * local  # away from the camera, across the branch
        if np.linalg.norm(e2) < 1e-6:
            continue
        e2 /= np.linalg.norm(e2)
        e1 = np.cross(local, e2)
        rel = segment - origin
        xy = np.column_stack([rel @ e1, rel @ e2])
        chord = float(np.percentile(xy[:, 0], 98) - np.percentile(xy[:, 0], 2))
        fitted = fit_arc(xy, tolerance_mm, max(chord / 2.0, 0.5), max_radius_mm, rng)
        if fitted is None:
            continue
        c, r, inliers = fitted
        radii.append(r)
        centres.append(origin + c[0] * e1 + c[1] * e2)
        residuals.append(np.abs(np.linalg.norm(xy[inliers] - c, axis=1) - r))
    if not radii:
        return {"reason": "no segment gave a cross-section circle (too few points or a flat surface)"}
    radii_arr = np.asarray(radii)
    diameter = 2.0 * float(np.median(radii_arr))
    if len(radii) >= 2:
        uncertainty = 2.0 * _median_se(radii_arr, len(radii))
    else:
        rms = float(np.sqrt(np.mean(residuals[0] ** 2))) if residuals[0].size else float("nan")
        uncertainty = 2.0 * rms / math.sqrt(max(residuals[0].size, 1))
    centres_arr = np.asarray(centres)
    axis_direction = _principal_direction(centres_arr) if len(centres) >= 2 else direction
    if axis_direction @ direction < 0:
        axis_direction = -axis_direction
    axis_origin = centres_arr.mean(axis=0)
    return {
        "diameter_fit_mm": diameter,
        "diameter_fit_uncertainty_mm": float(uncertainty),
        "segments": len(radii),
        "axis_origin": axis_origin,
        "axis_direction": _oriented(axis_direction),
        "axis_points_mm": centres_arr,
    }


def width_diameter(valid: np.ndarray, surface_z: np.ndarray, fx: float) -> dict[str, Any]:
    """Diameter from the silhouette's width across its skeleton, times Z/f.

    At a Lee-skeleton pixel of the silhouette ``valid`` the Euclidean
    distance transform is half the width plus half a pixel, so the width is
    w = 2·DT - 1 px. A cylinder of diameter D whose front surface is at
    depth Z_s has its axis at Z_s + D/2 and projects w = f·D / (Z_s + D/2)
    wide, hence D = w·Z_s / (f - w/2). The estimate is the median over
    skeleton pixels with DT >= 1.5; its standard error counts one
    independent sample per branch width of skeleton.
    """
    from scipy.ndimage import distance_transform_edt
    from skimage.morphology import skeletonize

    if not valid.any():
        return {"reason": "no silhouette pixel with a depth"}
    dt = distance_transform_edt(np.pad(valid, 1))[1:-1, 1:-1]
    skeleton = skeletonize(valid, method="lee").astype(bool) & (dt >= 1.5) & np.isfinite(surface_z)
    if skeleton.sum() < 3:
        return {"reason": "the silhouette is too small for a skeleton"}
    width = 2.0 * dt[skeleton] - 1.0
    z = surface_z[skeleton].astype(np.float64)
    diameters = width * z / (fx - width / 2.0)
    return {
        "diameter_width_mm": float(np.median(diameters)),
        "diameter_width_uncertainty_mm": _median_se(diameters, skeleton.sum() / max(float(np.median(width)), 1.0)),
        "width_px": float(np.median(width)),
    }


def surface_distance(points: np.ndarray) -> tuple[float, float]:
    """Median distance from the camera to the surface points, and its standard error."""
    distance = np.linalg.norm(points, axis=1)
    return float(np.median(distance)), _median_se(distance, distance.size)


def segment_distance(origin: np.ndarray, direction: np.ndarray, low: float, high: float) -> float:
    """Distance from the camera to the axis segment ``origin + t·direction``, ``t`` in ``[low, high]``."""
    t = float(np.clip(-(origin @ direction), low, high))
    return float(np.linalg.norm(origin + t * direction))


def axis_angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle between two undirected axes, in degrees (0-90)."""
    cosine = abs(float(np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b))))
    return math.degrees(math.acos(min(cosine, 1.0)))


def true_geometry(
    axis_points: np.ndarray, radii: np.ndarray, instance_mask: np.ndarray, depth_mm: np.ndarray, fx: float, fy: float, cx: float, cy: float
) -> dict[str, Any] | None:
    """The ground truth of what a camera sees of one branch.

    The axis polyline is sampled every ~1 mm (radii interpolated); samples
    that project inside the instance's visible pixels are the visible part.
    ``diameter_mm`` is the median of 2r over them, ``axis_direction`` their
    principal direction; ``distance_mm`` is the median distance from the
    camera to the visible surface (true depth at the instance's pixels).
    """
    axis_points = np.asarray(axis_points, dtype=np.float64)
    radii = np.asarray(radii, dtype=np.float64)
    steps = np.linalg.norm(np.diff(axis_points, axis=0), axis=1)
    arc = np.r_[0.0, np.cumsum(steps)]
    s = np.linspace(0.0, arc[-1], max(2, int(arc[-1])))
    samples = np.column_stack([np.interp(s, arc, axis_points[:, i]) for i in range(3)])
    sample_radii = np.interp(s, arc, radii)
    height, width = instance_mask.shape
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.rint(fx * samples[:, 0] / samples[:, 2] + cx)
        v = np.rint(fy * samples[:, 1] / samples[:, 2] + cy)
    inside = (samples[:, 2] > 0) & (u >= 0) & (u < width) & (v >= 0) & (v < height)
    visible = np.zeros(samples.shape[0], dtype=bool)
    visible[inside] = instance_mask[v[inside].astype(int), u[inside].astype(int)]
    rows, cols = np.nonzero(instance_mask & np.isfinite(depth_mm))
    if visible.sum() < 2 or rows.size == 0:
        return None
    z = depth_mm[rows, cols].astype(np.float64)
    surface = np.column_stack([(cols - cx) * z / fx, (rows - cy) * z / fy, z])
    return {
        "diameter_mm": float(np.median(2.0 * sample_radii[visible])),
        "axis_direction": _principal_direction(samples[visible]),
        "distance_mm": float(np.median(np.linalg.norm(surface, axis=1))),
    }
