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
from dataclasses import dataclass
from typing import Any

import numpy as np

from stages.types import Box, Calibration

_MEDIAN_SE = 1.2533 * 1.4826


def _median_se(values: np.ndarray, n_independent: float) -> float:
    """Standard error of the median of ``values`` (see the module docstring)."""
    mad = float(np.median(np.abs(values - np.median(values))))
    return _MEDIAN_SE * mad / math.sqrt(max(n_independent, 1.0))


def principal_direction(points: np.ndarray) -> np.ndarray:
    """The points' first principal axis (2-D or 3-D), its sign fixed by :func:`_oriented`."""
    centred = points - points.mean(axis=0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    return _oriented(vt[0])


def _oriented(direction: np.ndarray) -> np.ndarray:
    """The unit vector with a deterministic sign: the larger of its X, Y components positive."""
    direction = direction / np.linalg.norm(direction)
    lead = 0 if abs(direction[0]) >= abs(direction[1]) else 1
    return direction if direction[lead] >= 0 else -direction


def ransac_line(
    points: np.ndarray, tolerance: float, rng: np.random.Generator, iterations: int = 256, score_points: int = 2000
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Robust 3-D line: RANSAC over point pairs, refined by PCA of the inliers.

    Hypotheses are counted on a random subset of at most ``score_points``
    points (the share of inliers of a line is estimated to within about
    1 % by 2000 points); the best one's inliers are found among all.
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
        scored = points[rng.choice(n, score_points, replace=False)] if n > score_points else points
        counts = (_line_dist2(scored, a, d) <= tolerance**2).sum(axis=0)
        top = int(np.argmax(counts))
        best = _line_dist2(points, a[top : top + 1], d[top : top + 1])[:, 0] <= tolerance**2
    centre = points[best].mean(axis=0)
    direction = principal_direction(points[best]) if best.sum() >= 2 else _oriented(np.array([1.0, 0.0, 0.0]))
    rel = points - centre
    dist = np.linalg.norm(rel - np.outer(rel @ direction, direction), axis=1)
    return centre, direction, dist <= tolerance


def _line_dist2(points: np.ndarray, a: np.ndarray, d: np.ndarray) -> np.ndarray:
    """(n, m) squared distances of n points to m lines through ``a`` with unit directions ``d``:
    :math:`|p - a|^2 - ((p - a) \\cdot d)^2`, as matrix products."""
    along = points @ d.T - (a * d).sum(axis=1)
    return (points**2).sum(axis=1)[:, None] - 2.0 * (points @ a.T) + (a**2).sum(axis=1) - along**2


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
    distance2 = (xy**2).sum(axis=1) - 2.0 * (centres @ xy.T) + (centres**2).sum(axis=1)[:, None]
    residual = np.abs(np.sqrt(np.maximum(distance2, 0.0)) - radii[:, None])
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
    centre: np.ndarray,
    direction: np.ndarray,
    *,
    segment_mm: float,
    tolerance_mm: float,
    max_radius_mm: float,
    min_segment_points: int,
    rng: np.random.Generator,
    bend_deg: float = 10.0,
    radius_bounds: tuple[float, float] | None = None,
) -> dict[str, Any]:
    """Diameter of a branch from the cross-sections of its surface points.

    The points (outliers removed, with their axis line ``centre`` +
    t·``direction``) are cut into segments of ``segment_mm`` along the line
    (so a curved branch is followed piecewise); in each, they are projected
    on the plane perpendicular to the segment's own direction where it
    differs from the line's by ``bend_deg`` or more (else the line's), with the
    second plane axis pointing away from the camera, and :func:`fit_arc`
    finds the cross-section circle. Its radius is at least half the chord
    the points span (a visible chord cannot exceed the diameter) and at most
    ``max_radius_mm``, or within ``radius_bounds`` (mm) where given. The diameter is twice the median segment radius, its
    uncertainty the standard error of that median over segments (the
    residual scatter of the one circle when there is one segment).
    """
    t = (points - centre) @ direction
    low, high = np.percentile(t, [1, 99])
    count = max(1, int(round((high - low) / segment_mm)))
    edges = np.linspace(low, high, count + 1)
    radii, residuals = [], []
    for k in range(count):
        segment = points[(t >= edges[k]) & (t <= edges[k + 1])]
        if segment.shape[0] < min_segment_points:
            continue
        origin = segment.mean(axis=0)
        # A piece's own principal direction wobbles by degrees (a few hundred points of a half
        # cylinder), and a tilted cut stretches the cross-section: follow it only where the
        # branch really bends, and not where it is noise.
        local = principal_direction(segment)
        if not bend_deg <= axis_angle_deg(local, direction) <= 45.0:
            local = direction
        e2 = _across(origin, local)
        if e2 is None:
            continue
        e1 = np.cross(local, e2)
        rel = segment - origin
        xy = np.column_stack([rel @ e1, rel @ e2])
        near_side, far_side = np.percentile(xy[:, 0], [2, 98])  # one partition for both (the same order statistics)
        chord = float(far_side - near_side)
        low, high = radius_bounds if radius_bounds is not None else (max(chord / 2.0, 0.5), max_radius_mm)
        fitted = fit_arc(xy, tolerance_mm, low, high, rng)
        if fitted is None:
            continue
        c, r, inliers = fitted
        radii.append(r)
        residuals.append(np.abs(np.linalg.norm(xy[inliers] - c, axis=1) - r))
    if not radii:
        return {"reason": "no segment gave a cross-section circle (too few points or a flat surface)"}
    radii_arr = np.asarray(radii)
    if len(radii) >= 2:
        uncertainty = 2.0 * _median_se(radii_arr, len(radii))
    else:
        rms = float(np.sqrt(np.mean(residuals[0] ** 2))) if residuals[0].size else float("nan")
        uncertainty = 2.0 * rms / math.sqrt(max(residuals[0].size, 1))
    return {
        "diameter_fit_mm": 2.0 * float(np.median(radii_arr)),
        "diameter_fit_uncertainty_mm": float(uncertainty),
        "segments": len(radii),
    }


def _across(point: np.ndarray, direction: np.ndarray) -> np.ndarray | None:
    """The unit vector perpendicular to ``direction`` that points away from the camera at ``point``."""
    view = point / np.linalg.norm(point)
    away = view - (view @ direction) * direction
    norm = np.linalg.norm(away)
    return None if norm < 1e-6 else away / norm


def axis_behind_surface(
    points: np.ndarray, centre: np.ndarray, direction: np.ndarray, diameter: float | None, segment_mm: float
) -> np.ndarray:
    """A point of the branch axis, a radius behind the front of the branch's surface.

    The camera sees a cylinder's front; along the middle of its silhouette
    the surface is a radius in front of the axis. The front is the 5th
    percentile of the points' depth across the line (the direction away
    from the camera), taken per ``segment_mm`` piece along the line (a
    curved branch's pieces lie at different depths) and the median over
    pieces; the axis runs half the diameter behind it.
    """
    away = _across(centre, direction)
    if away is None or diameter is None:
        return centre
    rel = points - centre
    t, depth = rel @ direction, rel @ away
    pieces = np.floor((t - t.min()) / segment_mm).astype(int)
    fronts = [np.percentile(depth[pieces == k], 5) for k in np.unique(pieces) if (pieces == k).sum() >= 10]
    front = float(np.median(fronts)) if fronts else float(np.percentile(depth, 5))
    return centre + (front + 0.5 * diameter) * away


def skeleton_main_path(skeleton: np.ndarray) -> np.ndarray:
    """The pixels (rows, cols as an (n, 2) array) of the longest geodesic path through a skeleton.

    Spurs of a skeleton end at the boundary, where the distance transform is
    small; the main path runs along the middle. Found with two Dijkstra
    passes over the 8-connected pixel graph of the skeleton's largest
    component (its diameter, exact on a tree).
    """
    from scipy.sparse import coo_matrix  # lazy, for start-up: scipy
    from scipy.sparse.csgraph import connected_components, dijkstra

    coords = np.argwhere(skeleton)
    if coords.shape[0] < 2:
        return coords
    label = np.full(skeleton.shape, -1, dtype=np.int64)
    label[coords[:, 0], coords[:, 1]] = np.arange(coords.shape[0])
    padded = np.pad(label, 1, constant_values=-1)
    rows, cols, weights = [], [], []
    for dr, dc in ((0, 1), (1, -1), (1, 0), (1, 1)):
        other = padded[coords[:, 0] + 1 + dr, coords[:, 1] + 1 + dc]
        keep = other >= 0
        rows.append(np.flatnonzero(keep))
        cols.append(other[keep])
        weights.append(np.full(int(keep.sum()), math.hypot(dr, dc)))
    n = coords.shape[0]
    graph = coo_matrix((np.concatenate(weights), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)).tocsr()
    _, component = connected_components(graph, directed=False)
    largest = np.bincount(component).argmax()
    start = int(np.flatnonzero(component == largest)[0])
    far = dijkstra(graph, directed=False, indices=start)
    a = int(np.nanargmax(np.where(np.isfinite(far), far, -1)))
    distances, previous = dijkstra(graph, directed=False, indices=a, return_predecessors=True)
    b = int(np.nanargmax(np.where(np.isfinite(distances), distances, -1)))
    path = [b]
    while path[-1] != a:
        path.append(int(previous[path[-1]]))
    return coords[path[::-1]]


def _path_normals(path: np.ndarray, span: int = 3) -> np.ndarray:
    """Unit normals (n, 2; row, column) of a skeleton path, from its tangent over ``span`` pixels either side."""
    ahead = path[np.minimum(np.arange(len(path)) + span, len(path) - 1)]
    behind = path[np.maximum(np.arange(len(path)) - span, 0)]
    tangent = (ahead - behind).astype(np.float64)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
    return np.column_stack([-tangent[:, 1], tangent[:, 0]])


def _path_widths(dt: np.ndarray, path: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """Silhouette width (px) at each pixel of a skeleton path, from the distance transform across it.

    Across a band the Euclidean distance to the background (pixel centres)
    is a tent of slope 1 whose peak H gives the width 2H - 1. A path pixel
    sits on the peak (odd widths) or half a pixel off it (even widths);
    with b its distance and c the larger of the distances one pixel either
    side along the path's normal, the tent's peak is (b + c + 1) / 2, so the
    width is b + c, exact for both.
    """
    from scipy.ndimage import map_coordinates  # lazy, for start-up: scipy

    centre = dt[path[:, 0], path[:, 1]]
    sides = [map_coordinates(dt, (path + sign * normal).T, order=1, mode="constant") for sign in (1.0, -1.0)]
    return centre + np.maximum(*sides)


@dataclass(frozen=True)
class EdgeSearch:
    """How :func:`silhouette_edges` finds a branch's edges in the image (lengths in this frame's pixels).

    ``reach_px``: how far beyond the mask's edge the profile runs (the
    background's colour is read on its outer half); ``band_px``: the
    half-length along the path averaged into one profile; ``min_contrast``:
    the RGB distance between branch and background below which a side's
    edge is the mask's (8-bit levels); ``tolerance``: a surface beyond an edge nearer than
    the branch by this fraction of its depth occludes it.
    """

    reach_px: float
    band_px: float
    min_contrast: float
    tolerance: float


_STEP_PX = 0.5


_NARROWED = 0.7  # a place of a silhouette narrower than this share of the widths around it is hidden


def _change_point(q: np.ndarray, s: np.ndarray, inside: np.ndarray, window_px: float = 2.0) -> np.ndarray:
    """Per row, the position where a profile ``q`` (0 on the branch, 1 beyond it) steps from 0 to 1.

    The step minimises the two-level squared error over the positions
    ``inside`` allows, i.e. the suffix sum of (1 - 2q) (texture on either
    side cannot move it far). It is refined by the area under the branch's
    share 1 - q within ``window_px`` of it: a sensor's pixel on the edge
    mixes the two colours by its coverage, so that area, counted from a
    pixel wholly on the branch, is the distance to the edge to a fraction of
    a pixel (exact for an edge along the pixel grid).
    """
    g = np.where(inside, 1.0 - 2.0 * np.nan_to_num(q, nan=0.5), 0.0)
    suffix = np.cumsum(g[:, ::-1], axis=1)[:, ::-1]
    suffix = np.where(inside, suffix, np.inf)
    k = np.argmin(suffix, axis=1)
    step = s[1] - s[0]
    half = int(round(window_px / step))
    lo, hi = np.clip(k - half, 0, len(s) - 1), np.clip(k + half, 0, len(s) - 1)
    share = 1.0 - np.clip(np.nan_to_num(q, nan=0.5), 0.0, 1.0)
    area = np.concatenate([np.zeros((len(q), 1)), np.cumsum(0.5 * (share[:, 1:] + share[:, :-1]) * step, axis=1)], axis=1)
    rows = np.arange(len(q))
    return s[lo] + area[rows, hi] - area[rows, lo]


def _masked_median(values: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """Per row and channel, the median of ``values`` (n, k, c) over the positions ``keep`` (n, k) marks; NaN
    where it marks none.

    ``np.nanmedian`` of the values with the others NaN, to the bit (the middle value, or the two middle ones'
    sum halved), from one sort instead of a masked median per channel.
    """
    ordered = np.sort(np.where(keep[..., None], values, np.nan), axis=1)  # NaN sorts last
    count = keep.sum(axis=1)
    rows = np.arange(values.shape[0])
    low, high = np.maximum(count - 1, 0) // 2, np.minimum(count // 2, values.shape[1] - 1)
    median = (ordered[rows, low] + ordered[rows, high]) / 2
    return np.where(count[:, None] > 0, median, np.nan)


def silhouette_edges(
    image: np.ndarray,
    silhouette: np.ndarray,
    raw: np.ndarray,
    path: np.ndarray,
    normal: np.ndarray,
    half: np.ndarray,
    z: np.ndarray,
    search: EdgeSearch,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The branch's width at each path pixel from its two edges in the image, and whether an edge is occluded.

    Across the path pixel (along ``normal``) the colour profile, averaged
    over ``band_px`` along the path, runs ``half + reach_px`` to each side
    (``half``: the silhouette's distance transform at the pixel). Each
    side's branch colour is the profile's median from ``half - 1.5 reach``
    to ``half - reach`` (the inner half of a thin silhouette): shading
    changes a cylinder's colour towards its edge, so the colour to step from
    is the one near it; its background the median over the outer half of
    the reach; the side's edge is where the profile steps from one to the
    other (:func:`_change_point` on the profile projected onto their
    difference; in the image's RGB, where a silhouette pixel is the mixture
    of the two colours by coverage, so the 0.5 crossing is the edge to a
    fraction of a pixel), so neither the mask's growth nor a stereo matcher's
    fattening moves it. A side whose two colours differ by less than
    ``min_contrast`` takes the silhouette's own edge (the same step on the
    mask). A side is occluded where the raw depth just beyond its edge is
    nearer than the branch (``tolerance``) or the profile leaves the frame:
    the width there is a part of the branch's.

    Returns ``(edges, occluded, located)``: per path pixel the distances (px)
    to its edge on the normal's side and on the other (n, 2), whether a side
    is occluded, and how many of its sides the image located.
    """
    from stages.geometry import _kernels  # lazy, for start-up: numba

    reach = float(search.reach_px)
    s = np.arange(0.0, float(half.max()) + reach + _STEP_PX, _STEP_PX)
    tangent = np.column_stack([normal[:, 1], -normal[:, 0]])
    along = np.arange(-math.floor(search.band_px), math.floor(search.band_px) + 1, dtype=np.float64)
    inside = silhouette.astype(np.float64)
    edges = np.zeros((len(path), 2))
    occluded = np.zeros(len(path), dtype=bool)
    located = np.zeros(len(path), dtype=np.int64)
    for sign in (1.0, -1.0):
        # the profile on this side, each position averaged over the band along the path
        profile = np.empty((len(path), len(s), image.shape[2]))
        mask_profile = np.empty((len(path), len(s)))
        outside_frame = np.empty((len(path), len(s)), dtype=bool)
        _kernels.edge_profiles(image, inside, path, normal, tangent, s, along, sign, profile, mask_profile, outside_frame)
        # the branch's colour on this side's part of it, short of the mask's edge (shading darkens or brightens a
        # cylinder towards its silhouette, and the mask may have grown by up to about half the reach)
        inner_high = np.maximum(half - reach, 0.5 * half)
        inner_low = np.minimum(np.maximum(half - 1.5 * reach, 0.0), 0.5 * half)
        inner = (s[None, :] >= inner_low[:, None]) & (s[None, :] <= np.maximum(inner_high, 1.0)[:, None])
        centre_colour = _masked_median(profile, inner)
        outer = (s[None, :] >= (half + 0.5 * reach)[:, None]) & (s[None, :] <= (half + reach)[:, None])
        background = _masked_median(profile, outer)
        contrast = background - centre_colour
        norm2 = np.sum(contrast**2, axis=1)
        q = np.einsum("nkc,nc->nk", profile - centre_colour[:, None, :], contrast) / np.maximum(norm2, 1e-12)[:, None]
        searchable = s[None, :] <= (half + 0.5 * reach)[:, None]
        image_edge = _change_point(q, s, searchable)
        mask_edge = _change_point(1.0 - mask_profile, s, searchable)
        clear = norm2 >= search.min_contrast**2
        edge = np.where(clear, image_edge, mask_edge)
        located += clear
        edges[:, 0 if sign > 0 else 1] = edge
        # the surface just beyond the edge, by the nearest pixel (a NaN would spread through an interpolation)
        beyond = path[:, None, :] + sign * (edge[:, None, None] + np.array([1.5, 2.5, 3.5])[None, :, None]) * normal[:, None, :]
        rows = np.clip(np.rint(beyond[..., 0]).astype(int), 0, raw.shape[0] - 1)
        cols = np.clip(np.rint(beyond[..., 1]).astype(int), 0, raw.shape[1] - 1)
        with np.errstate(invalid="ignore"):
            nearer = np.nanmin(np.where(np.isfinite(raw[rows, cols]), raw[rows, cols], np.inf), axis=1) < z * (1.0 - search.tolerance)
        leaves = (outside_frame & (s[None, :] <= edge[:, None] + 3.5)).any(axis=1)
        occluded |= nearer | leaves
    return edges, occluded, located


def _piece_paths(valid: np.ndarray, dt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The main skeleton path of each piece of a silhouette, less its ends, and the path's normals.

    A branch that a nearer one crosses shows as pieces; each is measured
    (the largest alone would be the base's or the tip's width of a tapering
    branch). A path's ends, within twice the distance transform of its end
    points, are left out, and with them pieces too short to have a middle;
    when no piece has one, the largest piece's whole path is the sample.
    """
    from scipy.ndimage import find_objects, label  # lazy, for start-up: scipy

    from stages.masks._erosion import lee_skeleton

    skeleton = lee_skeleton(valid).astype(bool)
    pieces, count = label(valid, structure=np.ones((3, 3), dtype=bool))
    paths, normals, whole = [], [], np.zeros((0, 2), dtype=np.int64)
    # each piece on its own bounding box: a silhouette of many small pieces (needles) costs their pixels, not
    # the crop once per piece
    on_skeleton = np.bincount(pieces[skeleton], minlength=count + 1)
    for piece, box in enumerate(find_objects(pieces), start=1):
        if on_skeleton[piece] < 3 and on_skeleton[piece] <= whole.shape[0]:
            continue  # its path, no longer than its skeleton, is too short to measure and to be the longest
        origin = np.array([box[0].start, box[1].start])
        path = skeleton_main_path(skeleton[box] & (pieces[box] == piece)) + origin
        if path.shape[0] > whole.shape[0]:
            whole = path
        if path.shape[0] < 3:
            continue
        along = np.r_[0.0, np.cumsum(np.hypot(*np.diff(path, axis=0).T))]
        half = dt[path[:, 0], path[:, 1]]
        inner = (along >= 2 * half) & (along <= along[-1] - 2 * half)
        if inner.sum() >= 3:
            normal = _path_normals(path)
            paths.append(path[inner])
            normals.append(normal[inner])
    if not paths:
        return whole, _path_normals(whole) if whole.shape[0] else np.zeros((0, 2))
    return np.concatenate(paths), np.concatenate(normals)


def width_diameter(
    valid: np.ndarray,
    surface_z: np.ndarray,
    calibration: Calibration,
    origin: tuple[int, int] = (0, 0),
    *,
    image: np.ndarray | None = None,
    raw: np.ndarray | None = None,
    search: EdgeSearch | None = None,
    max_samples: int = 400,
) -> dict[str, Any]:
    """Diameter from the silhouette's two edges across its skeleton and the rays through them.

    Along the main path of the Lee skeleton of each piece of the silhouette
    (:func:`_piece_paths`, :func:`skeleton_main_path`: spurs into boundary
    notches would read as narrow places) the edges on either side come from
    the image where ``image`` (the left image on the same crop), ``raw``
    (the unrefined depth) and ``search`` are given (:func:`silhouette_edges`),
    else from the Euclidean distance transform across the path
    (:func:`_path_widths`: exact for the mask, with its errors, half the
    width to each side); the paths' ends are left out (there DT measures the
    distance to the branch's end). The two rays tangent to a cylinder of
    radius r whose axis is ρ from the camera meet at the angle θ with
    sin(θ/2) = r/ρ, and ρ = ρ_s + r with ρ_s the distance to the surface
    between them (the front surface's depth ``surface_z`` at the path pixel
    along its ray), hence D = 2 ρ_s sin(θ/2) / (1 - sin(θ/2)) with θ the
    angle between the rays through the two edges (``calibration``;
    ``origin``: the crop's top-left pixel in the frame). Off the optical
    axis the image stretches a silhouette (by 22 % at a 1920-px frame's
    edge); the rays' angle does not; on the axis it is D = w·Z_s/(f - w/2).
    The estimate is the median over the path pixels whose edges no nearer
    surface, frame edge or narrowing (something in front, or a notch:
    under 70 % of the widths around it) hides; its standard error counts
    one independent sample per branch width of path. A branch hidden along
    most of its path (or with fewer than 3 clear pixels) is flagged
    ``width_occluded``, with an uncertainty of at least half the estimate.
    """
    if not valid.any():
        return {"reason": "no silhouette pixel with a depth"}
    from scipy.ndimage import percentile_filter  # lazy, for start-up: scipy

    from stages.masks._crops import squared_distance

    # the exact Euclidean distance transform, the box's outside as background (sqrt of exact integer squares:
    # the same bits whatever OpenCV's threads and vector units did)
    dt = np.sqrt(squared_distance(valid).astype(np.float64))
    path, normal = _piece_paths(valid, dt)
    deep = dt[path[:, 0], path[:, 1]] >= 1.5
    keep = np.isfinite(surface_z[path[:, 0], path[:, 1]]) & deep
    path, normal = path[keep], normal[keep]
    if path.shape[0] < 3:
        small = deep.sum() < 3
        return {"reason": "the silhouette is too small for a skeleton" if small else "the silhouette's skeleton has no refined depth"}
    path_px = path.shape[0]
    if path_px > max_samples:
        # evenly spaced along the path: the median and its error need no more, and the edge search costs per sample
        pick = np.linspace(0, path.shape[0] - 1, max_samples).round().astype(int)
        path, normal = path[pick], normal[pick]
    z = surface_z[path[:, 0], path[:, 1]].astype(np.float64)
    occluded = np.zeros(path.shape[0], dtype=bool)
    if image is not None and raw is not None and search is not None:
        edges, occluded, located = silhouette_edges(image, valid, raw, path, normal, dt[path[:, 0], path[:, 1]], z, search)
        from_image = float(located.sum()) / (2 * path.shape[0])
    else:
        edges, from_image = np.repeat(0.5 * _path_widths(dt, path, normal)[:, None], 2, axis=1), 0.0
    width = edges.sum(axis=1)
    # something in front (a needle, a twig, a branch too near in depth to tell) or a notch of the mask only ever
    # narrows a silhouette: a place much narrower than the branch around it is hidden too
    window = 2 * max(3, math.ceil(2.0 * float(np.median(width)) * path.shape[0] / path_px)) + 1
    occluded |= width < _NARROWED * percentile_filter(width, 80, size=window, mode="nearest")
    diameters = _ray_diameters(path + np.asarray(origin), normal, edges, z, calibration)
    clear = ~occluded
    share = float(occluded.mean())
    hidden = bool(share > 0.5 or clear.sum() < 3)
    if clear.sum() < 3:
        clear[:] = True
    chosen = diameters[clear]
    estimate = float(np.median(chosen))
    # one independent sample per branch width of the (clear part of the) path
    uncertainty = _median_se(chosen, path_px * chosen.size / len(diameters) / max(float(np.median(width)), 1.0))
    return {
        "diameter_width_mm": estimate,
        "diameter_width_uncertainty_mm": max(uncertainty, 0.5 * estimate) if hidden else uncertainty,
        "width_px": float(np.median(width[clear])),
        "width_occluded_share": share,
        "width_occluded": hidden,
        "width_edges_from_image": from_image,
    }


def _ray_diameters(path: np.ndarray, normal: np.ndarray, edges: np.ndarray, z: np.ndarray, c: Calibration) -> np.ndarray:
    """D = 2 ρ_s sin(θ/2) / (1 - sin(θ/2)) per path pixel (frame coordinates; see :func:`width_diameter`)."""

    def rays(rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        d = np.stack([(cols - c.cx) / c.fx, (rows - c.cy) / c.fy, np.ones_like(rows)], axis=1)
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    a = path + edges[:, :1] * normal
    b = path - edges[:, 1:] * normal
    cosine = np.clip(np.sum(rays(a[:, 0], a[:, 1]) * rays(b[:, 0], b[:, 1]), axis=1), -1.0, 1.0)
    half_sine = np.sin(0.5 * np.arccos(cosine))
    centre = path.astype(np.float64)
    rho = z * np.sqrt(((centre[:, 1] - c.cx) / c.fx) ** 2 + ((centre[:, 0] - c.cy) / c.fy) ** 2 + 1.0)
    return 2.0 * rho * half_sine / (1.0 - half_sine)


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
    axis_points: np.ndarray,
    radii: np.ndarray,
    instance_mask: np.ndarray,
    depth_mm: np.ndarray,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    shown: tuple[np.ndarray, Box] | None = None,
    box: Box | None = None,
) -> dict[str, Any] | None:
    """The ground truth of what a camera sees of one branch.

    The axis polyline is sampled every ~1 mm (radii interpolated); samples
    that project inside the instance's visible pixels are the visible part.
    ``diameter_mm`` is the median of 2r over them, or over those inside
    ``shown`` (a mask crop and its box: the part of the branch a measurement
    saw, e.g. one of two masks a segmenter split it into; a tapering
    branch's halves differ by a third) where at least two are;
    ``axis_direction`` their
    principal direction, ``axis_distance_mm`` the distance from the camera
    to the nearest of them; ``distance_mm`` is the median distance from the
    camera to the visible surface (true depth at the instance's pixels);
    ``cut_point_mm`` the visible axis point nearest the axis's first point,
    the branch's base at the trunk, where a pruner cuts. ``box``: the
    instance mask's bounding box, where its pixels are looked for (None: the
    whole mask).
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
    where = box if box is not None else Box(0, 0, height, width)
    rows, cols = np.nonzero(instance_mask[where.slices] & np.isfinite(depth_mm[where.slices]))
    rows, cols = rows + where.y0, cols + where.x0
    if visible.sum() < 2 or rows.size == 0:
        return None
    measured = visible
    if shown is not None:
        crop, box = shown
        r, c = v.astype(np.int64, copy=False) - box.y0, u.astype(np.int64, copy=False) - box.x0
        within = visible & (r >= 0) & (r < crop.shape[0]) & (c >= 0) & (c < crop.shape[1])
        within[within] = crop[r[within], c[within]]
        measured = within if within.sum() >= 2 else visible
    z = depth_mm[rows, cols].astype(np.float64)
    surface = np.column_stack([(cols - cx) * z / fx, (rows - cy) * z / fy, z])
    return {
        "diameter_mm": float(np.median(2.0 * sample_radii[measured])),
        "axis_direction": principal_direction(samples[visible]),
        "distance_mm": float(np.median(np.linalg.norm(surface, axis=1))),
        "axis_distance_mm": float(np.linalg.norm(samples[visible], axis=1).min()),
        "cut_point_mm": samples[np.flatnonzero(visible)[0]],
    }


def width_silhouette(mask: np.ndarray, box: Box, final: np.ndarray, raw: np.ndarray, tolerance: float) -> tuple[np.ndarray, np.ndarray]:
    """The segmenter mask's pixels whose raw depth agrees with the branch's final depth, and that depth.

    ``final`` is the branch's refined depth on the mask's box (NaN where it
    has none); each mask pixel is compared with the nearest pixel that has
    one (OpenCV's labelled 5x5 chamfer distance transform: the nearest to
    within a fraction of a pixel), so sky and the background behind a grown
    boundary drop out.
    """
    import cv2  # lazy, for start-up: OpenCV

    crop, raw = mask[box.slices], raw[box.slices]
    known = np.isfinite(final)
    if not known.any():
        return np.zeros_like(crop), final
    # each pixel's label is that of its nearest known pixel, and known pixels are labelled 1, 2, ... in raster order
    _, labels = cv2.distanceTransformWithLabels((~known).view(np.uint8), cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL)
    reference = final[known][labels - 1]
    valid = crop & ~(np.abs(raw - reference) > tolerance * reference)
    return valid, reference


def bootstrap_axis(
    points: np.ndarray, direction: np.ndarray, resamples: int, rng: np.random.Generator, subset: int = 2000
) -> tuple[float, float]:
    """Spread (degrees) of the principal direction and standard deviation of the 1-99 % length over resamples.

    Resampling ``m`` = at most ``subset`` points and scaling both spreads
    by :math:`\\sqrt{m / n}` gives the spread of all ``n`` (both shrink as
    :math:`1/\\sqrt{n}`) at a cost that does not grow with the branch.
    """
    from stages.geometry import _kernels  # lazy, for start-up: numba

    n = points.shape[0]
    if n > subset:
        points = points[rng.choice(n, subset, replace=False)]
    shrink = math.sqrt(points.shape[0] / n)
    samples = points[rng.integers(0, points.shape[0], (resamples, points.shape[0]))]
    centred = samples - samples.mean(axis=1, keepdims=True)
    # each resample's principal direction: the top eigenvector of its scatter matrix (its first singular vector)
    scatter = np.empty((centred.shape[0], centred.shape[2], centred.shape[2]))
    _kernels.scatter_matrices(centred, scatter)
    principal = np.linalg.eigh(scatter)[1][:, :, -1]
    cosine = np.abs(principal @ direction) / np.linalg.norm(principal, axis=1)
    angles = np.degrees(np.arccos(np.minimum(cosine, 1.0)))
    low, high = np.percentile(centred @ direction, [1, 99], axis=1)
    return shrink * float(np.sqrt(np.mean(np.square(angles)))), shrink * float(np.std(high - low))
