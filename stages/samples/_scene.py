"""A synthetic Radiata-pine stereo scene with exact ground truth.

:func:`render_forest_scene` builds a pruning scene like the paper's input
([Lin26]_, "Data Acquisition": a ZED Mini, 1920x1080, fx = 1120 px,
B = 63 mm, branches 1-2 m away): a trunk, thick and thin branches that taper,
bend and cross at different depths, needle clumps touching some of them,
darker trees 4-10 m behind and a bright sky. Both views of the rectified pair
are ray cast with exact ray-quadric intersections and supersampled, so
silhouette pixels mix branch and sky colour as a real sensor's do. It returns
the images with ground-truth depth, disparity and per-branch visible masks,
and SAM-like masks that carry the defects the paper's Versions 2-4 remove
(boundary contamination, foliage fragments, overlaps at crossings, low-score
masks that the ``s_k > 0.7`` filter drops).

Conventions: millimetres; left-camera coordinates with X right, Y down and
Z along the optical axis; pixel ``(u, v)`` has its centre at integer
coordinates, so the ray through it has direction
``((u - cx) / fx, (v - cy) / fy, 1)`` and its ray parameter *is* the depth Z.

References
----------
.. [Lin26] Y. Lin, B. Xue, M. Zhang, S. Schofield and R. Green, "Progressive
   Per-Branch Depth Optimization for DEFOM-Stereo and SAM3 Joint Analysis in
   UAV Forestry Applications", sections "Introduction" and "Data Acquisition".

The scene is built in :mod:`stages.samples._layout`, textured in
:mod:`stages.samples._textures`, ray cast in :mod:`stages.samples._raycast`,
and its SAM-like masks made in :mod:`stages.samples._sam_masks`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from stages._validate import check_int, check_real
from stages.samples._camera import _camera
from stages.samples._flight import seen_from
from stages.samples._layout import _FAR_TREE, _SKY, _Geometry, _image_widths, _Layout, _layout, _pruner_layout
from stages.samples._raycast import LIGHTING, _render_view, _shadow_map, _View
from stages.samples._sam_masks import _imitate_sam
from stages.samples._textures import _sky

__all__ = ["ForestScene", "render_forest_scene", "forest_layout", "camera_shift_mm", "nearest_depth_mm"]


#: The scene layouts by name: ``pruner`` (the default) and ``classic`` (the scene before it, to reproduce
#: earlier numbers).
LAYOUTS = ("pruner", "classic")


def forest_layout(
    seed: int, *, layout: str = "pruner", n_thick: int = 5, n_thin: int = 2, n_foliage: int = 4, n_far_trees: int = 3
) -> _Layout:
    """The 3-D scene :func:`render_forest_scene` renders for these arguments (mm, the unmoved left camera's frame)."""
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {', '.join(LAYOUTS)}, got {layout!r}")
    build = _pruner_layout if layout == "pruner" else _layout
    return build(
        np.random.default_rng(np.random.SeedSequence(seed).spawn(4)[0]),
        n_thick=n_thick,
        n_thin=n_thin,
        n_foliage=n_foliage,
        n_far_trees=n_far_trees,
    )


_BASELINE_MM = 63.0


_NEAREST_MM = 300.0  # a camera moved in no nearer than this to any surface: the scene is not built for closer


def camera_shift_mm(layout: _Layout, distance_factor: float) -> float:
    """How far back (mm, along the optical axis) the camera moves so that the target branches' median
    depth is ``distance_factor`` times the layout's: ``(factor - 1)`` times that median (forward below 1).

    Raises ValueError when the move brings the camera nearer than 300 mm to the scene's nearest surface
    (:func:`nearest_depth_mm`), naming the least factor the layout takes.
    """
    median = float(np.median(np.concatenate([pts[:, 2] for pts, _, _ in layout.tubes])))
    shift = (distance_factor - 1.0) * median
    nearest = nearest_depth_mm(layout)
    if nearest + shift < _NEAREST_MM:
        least = 1.0 - (nearest - _NEAREST_MM) / median
        raise ValueError(
            f"distance_factor {distance_factor:g} brings the camera within {max(nearest + shift, 0.0):.0f} mm of the scene's nearest "
            f"surface; this layout takes distance_factor >= {math.ceil(least * 100) / 100:g}"
        )
    return float(shift)


def nearest_depth_mm(layout: _Layout) -> float:
    """The depth of the layout's nearest surface from the unmoved camera (mm): the cones' rims and the
    ellipsoids' bounding capsules."""
    g = layout.geometry
    cones = float(g.cone_rim[..., 2].min()) if g.n_cones else math.inf
    ellipsoids = float((np.minimum(g.cap_a[:, 2], g.cap_b[:, 2]) - g.cap_r).min()) if len(g.cap_r) else math.inf
    return min(cones, ellipsoids)


def _shadow_bounds(g: _Geometry, semantic: np.ndarray) -> np.ndarray:
    """Points spanning what can be shadowed that a camera sees near: every primitive but the far trees'."""
    near = semantic[g.obj] != _FAR_TREE
    cones, ells = near[: g.n_cones], near[g.n_cones :]
    return np.concatenate([g.cone_rim[cones].reshape(-1, 3), g.cap_a[ells], g.cap_b[ells]])


@dataclass(frozen=True)
class ForestScene:
    """A rendered stereo pair with its ground truth.

    Attributes
    ----------
    left, right : (H, W, 3) ndarray of uint8
        Rectified RGB pair; the right camera is the left one translated by
        ``baseline_mm`` along +X, so a point at depth Z appears at
        ``x_right = x_left - fx * B / Z`` on the same row.
    calibration : dict
        ``fx, fy, cx, cy`` (px), ``baseline_mm``, ``doffs`` (= 0, both
        cameras share ``cx``), ``width``, ``height``.
    depth_mm : (H, W) ndarray of float32
        Z of the surface hit by the ray through each left pixel's centre;
        NaN where that ray sees sky.
    disparity : (H, W) ndarray of float32
        ``fx * B / depth_mm``; NaN for sky.
    depth_right_mm : (H, W) ndarray of float32
        The same for the right view (for occlusion-aware checks).
    semantic : (H, W) ndarray of uint8
        Class of the surface at each left pixel centre, coded by
        :data:`SEMANTIC_CLASSES`.
    branch_ids : (H, W) ndarray of int32
        The target branch whose surface ``depth_mm`` measures at each left
        pixel, -1 for anything else.
    instance_masks : (K, H, W) ndarray of bool
        Visible pixels of each pruning-target branch in the left view: those
        at least half covered by sub-samples whose nearest surface is the
        branch. Mutually disjoint.
    branches : list of dict
        One per instance mask, in the same order: ``id``, ``thin``,
        ``radius_mm`` (mean), ``radius_base_mm``, ``radius_tip_mm``,
        ``axis_points_mm`` ((n, 3) joints of the axis polyline),
        ``radii_mm`` ((n,) radius at each joint), ``width_px`` and
        ``width_px_max`` (mean and largest image width of its in-frame part
        in this image's pixels).
    sam_masks : (M, H, W) ndarray of bool
        SAM-like masks in shuffled order.
    sam_scores : (M,) ndarray of float32
        Their confidence scores.
    sam_ids : (M,) ndarray of int64
        The branch id each SAM-like mask imitates, -1 for a spurious one
        (a merged mask: the branch holding the most of it).
    sam_errors : tuple of str
        Per mask, the segmenter's errors it carries, ``+``-joined: ``grown``
        (outward into the background, foliage and a crossing branch),
        ``tip_missing``, ``split`` (one of two masks of one branch),
        ``merged`` (two crossing branches in one mask), ``duplicate`` (half
        of a branch again, low score), ``foliage``, ``shadow`` and ``trunk``
        (false positives); ``missed`` is not a mask: see ``branches``.
    """

    left: np.ndarray
    right: np.ndarray
    calibration: dict[str, float]
    depth_mm: np.ndarray
    disparity: np.ndarray
    depth_right_mm: np.ndarray
    semantic: np.ndarray
    branch_ids: np.ndarray
    instance_masks: np.ndarray
    branches: list[dict[str, Any]]
    sam_masks: np.ndarray
    sam_scores: np.ndarray
    sam_ids: np.ndarray
    sam_errors: tuple[str, ...] = ()


def render_forest_scene(
    *,
    seed: int = 0,
    scale: float = 1.0,
    n_thick: int = 5,
    n_thin: int = 2,
    noise_sigma: float = 2.0,
    supersample: int = 3,
    n_foliage: int = 4,
    n_far_trees: int = 3,
    lighting: str = "sun",
    distance_factor: float = 1.0,
    layout: str = "pruner",
    pose: tuple[np.ndarray, np.ndarray] | None = None,
    frame: int | None = None,
) -> ForestScene:
    """Render a synthetic Radiata-pine stereo pair with exact ground truth.

    Parameters
    ----------
    seed : int, >= 0
        Seeds the scene layout, the two views' sensor noise and the SAM-like
        masks (independent streams); equal seeds give equal scenes bit for bit.
    scale : float in (0, 2]
        Image size and intrinsics relative to the paper's camera: width
        ``round(1920 s)``, height ``round(1080 s)``, ``fx = fy = 1120 s``,
        ``cx = 960 s``, ``cy = 540 s``; the baseline stays 63 mm and the
        3-D scene is the same at every scale.
    n_thick : int, >= 0
        Thick target branches (about 40-120 px wide at full scale), leaving
        the trunk; every second one crosses the one above it, in front.
    n_thin : int, >= 0
        Thin target branches, at most 22 px wide at full scale (below
        2 r_e = 30 px, so V2's erosion deletes them), leaving thick ones.
        ``n_thick + n_thin`` must be at least 1.
    noise_sigma : float in [0, 50]
        Standard deviation of the Gaussian sensor noise, 8-bit levels,
        drawn independently per view, pixel and channel before rounding.
    supersample : odd int in [1, 7]
        Sub-sample rays per pixel along each axis. Odd, so that the central
        sub-sample ray passes through the pixel centre and defines the
        ground truth.
    n_foliage : int, >= 0
        Needle clumps, each touching a target branch.
    n_far_trees : int, >= 0
        Darker trees 4-10 m behind.
    lighting : {"sun", "overcast", "low_sun", "backlit"}
        The light (:data:`stages.samples._raycast.LIGHTING`) and the sky
        with it: a sun above, left and behind the camera under a blue sky;
        an overcast grey sky and soft light; a low sun from the side, the
        far side of every branch nearly black; the sun behind the branches
        (the sides the camera sees in shade) in a bright hazy sky. The
        ``pruner`` layout casts shadows (a shadow map along the light,
        [Wil78]_ in :mod:`stages.samples._raycast`, over everything but the
        far trees); ``classic`` casts none.
    distance_factor : float in [0.25, 8]
        The camera moved back along its optical axis (forward, below 1)
        until the target branches' median depth is this factor times the
        layout's (:func:`camera_shift_mm`): the same branches, seen farther
        and so smaller, with more of their surroundings in the frame, as a
        camera's far frames are. The truth is in the moved camera's frame.
    layout : {"pruner", "classic"}
        ``pruner``: a pruner's view (:func:`stages.samples._layout._pruner_layout`):
        branches of 20-50 mm from the trunk (one in five 55-90 mm), twigs of
        10-18 mm from them, ``thin`` those under 30 px at full scale (what
        V2's erosion deletes), needle clumps that may cover them, other
        trees' stems and needle masses behind, cast shadows, and SAM-like
        masks with a segmenter's errors both ways (below). ``classic``: the
        scene before it (thick branches 50-95 px wide, thin ones under
        22 px, the sky behind, no shadows, masks grown outward only), bit
        for bit, to reproduce earlier numbers.

    Returns
    -------
    scene : ForestScene
        See :class:`ForestScene` for the fields.

    Raises
    ------
    ValueError
        If a parameter is out of range; the message names it.

    Notes
    -----
    Left camera at the origin, right camera at ``(B, 0, 0)``. Pixel
    ``(u, v)``'s rays are ``O + t D`` with
    ``D = ((u - cx) / fx, (v - cy) / fy, 1)``, so t is the depth Z and

    .. math:: d = f_x B / Z, \\qquad x_R = x_L - d .

    Branches and trunks are swept circles along quadratic Bezier axes,
    ``P(t) = (1-t)^2 P_0 + 2t(1-t) P_1 + t^2 P_2``, sampled into mitred cone
    segments with a radius tapering linearly along the axis and spherical
    ends; needles, foliage cores and distant crowns are ellipsoids. Each ray
    takes the nearest analytic hit ([Pha16]_); colour is
    ``albedo (0.38 + 0.72 max(0, n . L))`` with the albedo a procedural
    texture of surface coordinates ([Ebe03]_), so both views see the same
    surface pattern; sky depends on the ray direction only. Pixel colour is
    the mean of the sub-sample colours, then noise and uint8 rounding.
    Ground-truth depth, disparity, ``semantic`` and ``branch_ids`` come
    from the central sub-sample; ``instance_masks`` from coverage (at least half the
    sub-samples), so at a silhouette a pixel may be in a mask while its
    centre sees sky, or the reverse. Cost scales with the pixels covered:
    each primitive only tests the rays of a tight image rectangle.

    SAM-like masks ([Kir23]_, defects as in [Lin26]_'s Introduction): each
    branch's true mask grown 2-6 px into sky and far trees (irregularly),
    plus the pixels of a touching needle clump within 15-40 px, plus an
    adjoining branch's pixels within 3-10 px (so crossing masks overlap),
    scored 0.75-0.98; then a needle-clump mask (id -1) and a duplicate of
    half of one branch's mask, scored 0.35-0.68. Distances are full-scale
    pixels times ``scale`` (at least 1 px), keeping their ratio to the
    paper's r_e = 15 px, which the pipeline converts by the same scale.
    With the ``pruner`` layout the masks also err the other way and beyond
    the boundary (:func:`stages.samples._sam_masks._segmenter_errors`): a
    twig missed (``branches[k]["segmented"]`` is False), two crossing
    branches merged, a tip missing, a branch split in two, and a cast shadow
    and a trunk patch as confident false positives; ``sam_errors`` names
    each mask's.

    Examples
    --------
    >>> scene = render_forest_scene(scale=0.1, supersample=1)
    >>> scene.left.shape, len(scene.branches), bool(np.isnan(scene.depth_mm[0, -1]))
    ((108, 192, 3), 7, True)
    """
    seed = check_int(seed, "seed", minimum=0)
    scale = check_real(scale, "scale", low=0.0, high=2.0, low_open=True)
    n_thick = check_int(n_thick, "n_thick", minimum=0)
    n_thin = check_int(n_thin, "n_thin", minimum=0)
    if n_thick + n_thin < 1:
        raise ValueError(f"n_thick + n_thin must be >= 1, got n_thick={n_thick}, n_thin={n_thin}")
    noise_sigma = check_real(noise_sigma, "noise_sigma", low=0.0, high=50.0, low_open=False)
    supersample = check_int(supersample, "supersample", minimum=1)
    if supersample % 2 == 0 or supersample > 7:
        raise ValueError(f"supersample must be an odd integer in [1, 7], got {supersample}")
    n_foliage = check_int(n_foliage, "n_foliage", minimum=0)
    n_far_trees = check_int(n_far_trees, "n_far_trees", minimum=0)
    if lighting not in LIGHTING:
        raise ValueError(f"lighting must be one of {', '.join(LIGHTING)}, got {lighting!r}")
    distance_factor = check_real(distance_factor, "distance_factor", low=0.25, high=8.0, low_open=False)
    cam = _camera(scale)
    if min(cam.width, cam.height) < 8:
        raise ValueError(f"scale must give an image at least 8 px high, got scale={scale}")

    if pose is not None and distance_factor != 1.0:
        raise ValueError("a moved camera (pose) needs distance_factor = 1: move the camera with the pose instead")
    # the layout's stream is the first child of the seed (forest_layout); noise and masks draw from the others,
    # or from the frame's own when the scene is one frame of a sequence
    streams = np.random.SeedSequence(seed).spawn(4)[1:]
    if frame is not None:
        streams = np.random.SeedSequence([seed, check_int(frame, "frame", minimum=0)]).spawn(3)
    left_rng, right_rng, sam_rng = (np.random.default_rng(s) for s in streams)
    name = layout
    arrangement = forest_layout(seed, layout=name, n_thick=n_thick, n_thin=n_thin, n_foliage=n_foliage, n_far_trees=n_far_trees)
    shadows = name == "pruner"
    n_targets = len(arrangement.tubes)
    if distance_factor != 1.0:
        pose = (np.eye(3), np.array([0.0, 0.0, -camera_shift_mm(arrangement, distance_factor)]))
    sky = _sky(cam, {"overcast": "overcast", "backlit": "bright"}.get(lighting, "blue"))
    geometry, light, tubes = arrangement.geometry, LIGHTING[lighting], arrangement.tubes
    if pose is not None:
        geometry, light, tubes = seen_from(arrangement, light, *pose)

    shadow = _shadow_map(geometry, light, _shadow_bounds(geometry, arrangement.semantic)) if shadows else None

    def sensor(view: _View, rng: np.random.Generator) -> np.ndarray:
        noise = rng.normal(0.0, noise_sigma, view.colour.shape) if noise_sigma else 0.0
        return np.clip(np.rint(view.colour + noise), 0, 255).astype(np.uint8)

    def view(baseline: float, labelled: int, rng: np.random.Generator) -> tuple[_View, np.ndarray]:
        rendered = _render_view(geometry, cam, baseline, supersample, sky, labelled, light, shadow)
        return rendered, sensor(rendered, rng)

    # the two views share nothing but read-only geometry, and NumPy releases the GIL in its large
    # loops: rendered side by side, the pair takes little more than one view on two cores
    from concurrent.futures import ThreadPoolExecutor  # lazy, for start-up: concurrent.futures

    with ThreadPoolExecutor(2) as pool:
        right_job = pool.submit(view, _BASELINE_MM, 0, right_rng)
        left, left_image = view(0.0, n_targets, left_rng)
        right, right_image = right_job.result()

    def nan_for_sky(depth: np.ndarray) -> np.ndarray:
        return np.where(np.isfinite(depth), depth, np.nan).astype(np.float32)

    depth = nan_for_sky(left.depth)
    assert left.labels is not None
    instance = left.labels[None] == np.arange(n_targets)[:, None, None]
    semantic = np.where(left.obj >= 0, arrangement.semantic[left.obj], _SKY).astype(np.uint8)
    tips = [(float(u), float(v)) for u, v in (cam.project(pts[-1]) for pts, _, _ in tubes)]
    # in a sequence the segmenter's errors follow the branches (a branch hard to segment stays so from frame to
    # frame: the same twig missed, the same pair merged), drawn from the scene's seed; the growth is each frame's
    error_rng = None if frame is None else np.random.default_rng(np.random.SeedSequence([seed, 0x5E6]))
    sam_masks, sam_scores, sam_ids, sam_errors, missed = _imitate_sam(
        instance,
        left.obj,
        semantic,
        arrangement.touching,
        scale=scale,
        rng=sam_rng,
        error_rng=error_rng,
        errors=name == "pruner",
        shadow=left.shadow,
        thin=[thin for _, _, thin in tubes],
        tips=tips,
    )
    branches = []
    for k, (pts, radii, thin) in enumerate(tubes):
        widths, inside = _image_widths(pts, radii, cam)
        widths = widths[inside] if inside.any() else widths
        branches.append(
            {
                "id": k,
                "thin": thin,
                "radius_mm": float(radii.mean()),
                "radius_base_mm": float(radii[0]),
                "radius_tip_mm": float(radii[-1]),
                "axis_points_mm": pts.copy(),
                "radii_mm": radii.copy(),
                "width_px": float(widths.mean()),
                "width_px_max": float(widths.max()),
                "segmented": k not in missed,
            }
        )
    calibration = {
        "fx": cam.fx,
        "fy": cam.fy,
        "cx": cam.cx,
        "cy": cam.cy,
        "baseline_mm": _BASELINE_MM,
        "doffs": 0.0,
        "width": cam.width,
        "height": cam.height,
    }
    return ForestScene(
        left=left_image,
        right=right_image,
        calibration=calibration,
        depth_mm=depth,
        disparity=(cam.fx * _BASELINE_MM / depth).astype(np.float32),
        depth_right_mm=nan_for_sky(right.depth),
        semantic=semantic,
        branch_ids=np.where(left.obj < n_targets, left.obj, -1).astype(np.int32),
        instance_masks=instance,
        branches=branches,
        sam_masks=sam_masks,
        sam_scores=sam_scores,
        sam_ids=sam_ids,
        sam_errors=sam_errors,
    )
