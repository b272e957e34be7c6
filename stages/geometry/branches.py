"""Per-branch geometry for pruning: axis, length, orientation, distance and diameter."""

from __future__ import annotations

import logging
import math
from typing import Any, Literal

import numpy as np
from pydantic import Field

from dagpipe import Config, stage
from stages._config import Fraction, PixelLength
from stages.geometry import _geometry as geo
from stages.geometry.pointcloud import back_project
from stages.types import (
    Box,
    BranchDepths,
    BranchGeometry,
    BranchRecord,
    Depth,
    MaskSet,
    PointClouds,
    StereoPair,
)

log = logging.getLogger(__name__)


class BranchGeometryConfig(Config):
    # min_points and min_segment_points are sample sizes of the fits, not extents in the scene: they are this
    # frame's points at any scale (pixel fields of other stages convert with reference_width)
    min_points: int = Field(200, ge=10, description="fewer points than this: the branch is not measured (null with a reason)")
    max_points: int = Field(20000, ge=100, description="points used per branch (a seeded random subset beyond this)")
    line_tolerance_mm: float = Field(100.0, gt=0, description="points further than this from the RANSAC axis line are outliers")
    segment_mm: float = Field(80.0, gt=0, description="length of the pieces a branch is cut into for the cross-section fits")
    fit_tolerance_mm: float = Field(3.0, gt=0, description="RANSAC inlier distance to a cross-section circle")
    max_radius_mm: float = Field(300.0, gt=0, description="largest cross-section radius considered")
    min_segment_points: int = Field(50, ge=3, description="fewest points for a cross-section fit")
    depth_tolerance: Fraction = Field(
        0.05, description="width silhouette: segmenter-mask pixels whose depth is within this fraction of the branch's"
    )
    diameter_from: Literal["width", "fit"] = Field("width", description="which estimate is reported as diameter_mm")
    width_edges: Literal["image", "mask"] = Field(
        "image", description="width estimate: the branch's edges found in the left image across the silhouette, or the mask's own"
    )
    edge_reach: PixelLength = Field(
        10.0, gt=0.0, le=100.0, description="width edges: how far beyond the mask's edge to look (px; background on the outer half)"
    )
    edge_band: PixelLength = Field(
        2.0, ge=0.0, le=20.0, description="width edges: half-length along the branch averaged into one profile (px)"
    )
    edge_min_contrast: float = Field(
        20.0,
        ge=0.0,
        description="width edges: RGB distance (8-bit levels) of branch and background below which a side keeps the mask's edge",
    )
    fit_chord_bound: Fraction | None = Field(
        0.25,
        description="cylinder fit: its radius kept within this fraction of half the silhouette's width estimate (the "
        "visible chord); a depth too noisy for a thin branch's sag reads its arc as any circle; null: free",
    )
    fit_depth: Literal["raw", "refined"] = Field(
        "raw", description="cylinder fit: the depth before the depth stages (their smoothing flattens the cross-section) or after"
    )
    bootstrap: int = Field(50, ge=2, le=1000, description="resamples for the axis and length uncertainties")
    seed: int = Field(0, ge=0)


def measure_branch(
    config: BranchGeometryConfig,
    branch_id: int,
    points: np.ndarray,
    fx: float,
    width: dict[str, Any] | None = None,
    fit_points: np.ndarray | None = None,
) -> BranchRecord:
    """One branch's record: ``points`` its refined surface, ``width`` the silhouette's estimate
    (:func:`stages.geometry._geometry.width_diameter`; None: the branch has no segmenter mask),
    ``fit_points`` the surface the cylinder fit takes (None: ``points``)."""
    width = width if width is not None else {"reason": "no segmenter mask for this branch"}
    record: dict[str, Any] = {"id": int(branch_id), "points": int(points.shape[0])}
    if points.shape[0] < config.min_points:
        return BranchRecord(**record, reason=f"{points.shape[0]} points, fewer than min_points = {config.min_points}")
    rng = np.random.default_rng([config.seed, int(branch_id)])
    if points.shape[0] > config.max_points:
        points = points[np.sort(rng.choice(points.shape[0], config.max_points, replace=False))]
    points = points.astype(np.float64)
    distance, distance_se = geo.surface_distance(points)
    record.update(distance_mm=distance, distance_uncertainty_mm=distance_se)

    centre, direction, near = geo.ransac_line(points, config.line_tolerance_mm, rng)
    if fit_points is None:
        fit_points = points[near]
    else:
        if fit_points.shape[0] > config.max_points:
            fit_points = fit_points[np.sort(rng.choice(fit_points.shape[0], config.max_points, replace=False))]
        fit_points = fit_points.astype(np.float64)
        rel = fit_points - centre
        fit_points = fit_points[np.linalg.norm(rel - np.outer(rel @ direction, direction), axis=1) <= config.line_tolerance_mm]
    chord = width.get("diameter_width_mm")
    bounds = None
    if config.fit_chord_bound is not None and chord is not None:
        # an occluded silhouette's width is a lower bound: it bounds the radius from below only
        high = config.max_radius_mm if width.get("width_occluded") else 0.5 * chord * (1.0 + config.fit_chord_bound)
        bounds = (0.5 * chord * (1.0 - config.fit_chord_bound), high)
    fit = (
        geo.cylinder_fit(
            fit_points,
            centre,
            direction,
            segment_mm=config.segment_mm,
            tolerance_mm=config.fit_tolerance_mm,
            max_radius_mm=config.max_radius_mm,
            min_segment_points=config.min_segment_points,
            rng=rng,
            radius_bounds=bounds,
        )
        if fit_points.shape[0] >= config.min_segment_points
        else {"reason": f"{fit_points.shape[0]} points with a raw depth near the axis"}
    )
    record.update(
        {
            k: width.get(k)
            for k in ("diameter_width_mm", "diameter_width_uncertainty_mm", "width_px", "width_occluded_share", "width_occluded")
        }
    )
    if width.get("width_occluded") and config.diameter_from == "width":
        log.warning(
            "branch %d: a nearer surface or the frame hides its silhouette along %.0f %% of it: its diameter (%.1f mm) "
            "is a lower bound, reported with an uncertainty of half of it (width_occluded); diameter_from: fit measures "
            "it from the depth instead",
            branch_id,
            100 * width["width_occluded_share"],
            width["diameter_width_mm"],
        )
    record.update({k: fit.get(k) for k in ("diameter_fit_mm", "diameter_fit_uncertainty_mm")})
    record["width_reason"], record["fit_reason"] = width.get("reason"), fit.get("reason")
    chosen = width if config.diameter_from == "width" else fit
    record["diameter_mm"] = chosen.get(f"diameter_{config.diameter_from}_mm")
    record["diameter_uncertainty_mm"] = chosen.get(f"diameter_{config.diameter_from}_uncertainty_mm")

    origin = geo.axis_behind_surface(points[near], centre, direction, record["diameter_mm"], config.segment_mm)
    t = (points[near] - centre) @ direction
    low, high = (float(v) for v in np.percentile(t, [1, 99]))
    angle_se, length_se = geo.bootstrap_axis(points[near], direction, config.bootstrap, rng)
    radius_se = 0.5 * (record["diameter_uncertainty_mm"] or 0.0)
    record.update(
        length_mm=high - low,
        length_uncertainty_mm=length_se,
        axis_direction=[float(v) for v in direction],
        axis_uncertainty_deg=angle_se,
        axis_endpoints_mm=[[float(v) for v in origin + low * direction], [float(v) for v in origin + high * direction]],
        axis_distance_mm=geo.segment_distance(origin, direction, low, high),
        axis_distance_uncertainty_mm=math.hypot(distance_se, radius_se),
    )
    return BranchRecord(**record)


@stage("branch_geometry", outputs={"geometry": BranchGeometry}, pinned=("width_masks",))
def branch_geometry(
    config: BranchGeometryConfig,
    clouds: PointClouds,
    branch_depths: BranchDepths,
    width_masks: MaskSet,
    depth: Depth,
    stereo: StereoPair,
) -> BranchGeometry:
    """Per branch: a robust 3-D axis, its length and orientation, the distance from the camera and the diameter.

    - Axis: a RANSAC line through the branch's surface points
      (``line_tolerance_mm`` rejects depth outliers), refined by PCA of its
      inliers, then placed half the diameter behind the surface's front
      (:func:`stages.geometry._geometry.axis_behind_surface`); ``axis_direction`` is its unit vector,
      ``axis_endpoints_mm`` the 1st and 99th percentiles of the points along
      it, ``length_mm`` their distance (the chord, for a curved branch).
    - Distance: ``distance_mm``, the median distance from the camera to the
      branch's surface points, and ``axis_distance_mm``, from the camera to
      the axis segment.
    - Diameter, two ways: ``diameter_fit_mm`` from the
      cross-section circles of the surface points, piece by piece
      (:func:`stages.geometry._geometry.cylinder_fit`), on the depth before
      the depth stages by default (``fit_depth: raw``; the refined branch
      mask's pixels): V5's median and V6's guided and bilateral filters
      flatten a cross-section whose visible sag is a few mm, and a circle's
      radius grows as chord²/sag; by default its radius is kept within
      ``fit_chord_bound`` of half the width estimate, so the two are not
      independent (``fit_chord_bound: null`` frees it); and
      ``diameter_width_mm`` from the
      silhouette's width across its skeleton times Z/f
      (:func:`stages.geometry._geometry.width_diameter`). The silhouette is
      the segmenter's mask (``width_masks``, wired to ``score_filter`` in
      V1-V6: V2-V6 erode their masks by r_e on purpose, which would bias a
      width; so the width estimate is the same in every version by
      construction, and what the versions' depth changes is only its Z),
      less pixels whose raw depth disagrees with the branch's refined depth
      by more than ``depth_tolerance`` (a surface behind a grown boundary).
      Its width is measured between the branch's edges in the left image
      (``width_edges: image``, :func:`stages.geometry._geometry.silhouette_edges`):
      a mask grown into the sky, and a matcher that gives those pixels the
      branch's depth (SGBM's fattening), leave the image's edge where it is;
      ``mask`` takes the mask's own edges. Where a nearer surface or the
      frame bounds the silhouette (a crossing branch in front) those places
      are left out, and a branch hidden along most of its path is flagged
      ``width_occluded`` with a wider uncertainty, never a silent part of
      its diameter. ``diameter_from`` picks the one reported as
      ``diameter_mm``.

    Uncertainties: standard errors of medians (distance, diameters), a
    bootstrap over points (axis angle as the RMS angle to the estimate,
    length), and for ``axis_distance_mm`` the surface distance and radius
    errors combined. A branch with fewer than ``min_points`` points gets
    null fields and a ``reason``.
    """
    search = geo.EdgeSearch(config.edge_reach, config.edge_band, config.edge_min_contrast, config.depth_tolerance)
    pad = math.ceil(config.edge_reach + config.edge_band) + 4 if config.width_edges == "image" else 0
    height, width_px = depth.values.shape
    index = {int(i): k for k, i in enumerate(width_masks.ids)}
    records = []
    for k, branch_id in enumerate(int(i) for i in branch_depths.ids):
        points = clouds.points[clouds.branch == branch_id]
        width: dict[str, Any] | None = None
        m = index.get(branch_id)
        box = width_masks.box(m) if m is not None else None
        if m is not None and box is not None:
            # the profiles across the silhouette reach past the mask: its box grown by their length
            box = Box(max(box.y0 - pad, 0), max(box.x0 - pad, 0), min(box.y1 + pad, height), min(box.x1 + pad, width_px))
            final = branch_depths.on_box(k, box)
            silhouette, surface = geo.width_silhouette(width_masks.masks[m], box, final, depth.values, config.depth_tolerance)
            edges: dict[str, Any] = (
                {}
                if config.width_edges == "mask"
                else {"image": stereo.left[box.slices], "raw": depth.values[box.slices], "search": search}
            )
            width = geo.width_diameter(silhouette, surface, stereo.calibration, (box.y0, box.x0), **edges)
        fit_points = None
        if config.fit_depth == "raw" and len(branch_depths.masks[k]):
            own = branch_depths.box(k)
            rows, cols = np.nonzero(branch_depths.masks[k] & np.isfinite(depth.values[own.slices]))
            z = depth.values[own.slices][rows, cols]
            fit_points = back_project(cols + own.x0, rows + own.y0, z, stereo.calibration)
        records.append(measure_branch(config, branch_id, points, stereo.calibration.fx, width, fit_points))
    return BranchGeometry(tuple(records))
