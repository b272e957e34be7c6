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
.. [Pha16] M. Pharr, W. Jakob and G. Humphreys, *Physically Based Rendering*,
   3rd ed., Morgan Kaufmann, 2016: section 3.2 (ray-sphere, mapped here to
   ellipsoids by an affine change of frame), section 3.5 (ray-cone) and
   section 7 (supersampling as box-filtered anti-aliasing).
.. [Ebe03] D. S. Ebert, F. K. Musgrave, D. Peachey, K. Perlin and S. Worley,
   *Texturing and Modeling: A Procedural Approach*, 3rd ed., Morgan
   Kaufmann, 2003: lattice value noise and its fractal sums.
.. [Kir23] A. Kirillov et al., "Segment Anything", ICCV 2023 (the masks that
   ``sam_masks`` imitate).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from stages._validate import check_int, check_real

__all__ = ["SEMANTIC_CLASSES", "ForestScene", "render_forest_scene"]

#: Codes of :attr:`ForestScene.semantic`.
SEMANTIC_CLASSES: dict[str, int] = {"sky": 0, "branch": 1, "trunk": 2, "foliage": 3, "far_tree": 4}
_SKY, _BRANCH, _TRUNK, _FOLIAGE, _FAR_TREE = SEMANTIC_CLASSES.values()

# The paper's ZED Mini ([Lin26], "Data Acquisition").
_FULL_WIDTH, _FULL_HEIGHT = 1920, 1080
_FULL_FOCAL_PX = 1120.0
_BASELINE_MM = 63.0

# Texture kinds: bark is a function of (arc length, angle around the axis),
# so it stays fixed to a bending, tapering tube; solid of the 3-D position.
_BARK, _SOLID = 0, 1
# Shading classes, each shaded in one pass: bark cones, bark end caps
# (ellipsoids), solid ellipsoids.
_CONE_BARK, _CAP_BARK, _SOLID_ELLIPSOID = 0, 1, 2
# Sun above, left and behind the camera; the ambient term keeps shadowed
# bark dark grey rather than black, as sky light does.
_LIGHT = (np.array([-0.35, -0.8, -0.5]) / np.linalg.norm([-0.35, -0.8, -0.5])).astype(np.float32)
_AMBIENT, _DIFFUSE = 0.38, 0.72
# Overlap of neighbouring cone segments past their shared mitre plane, as a
# fraction of the radius (see `_cone_table`).
_MITRE_OVERLAP = 0.02
# Sub-sample rays per row band (bounds the band's buffers) and candidate
# (ray, primitive) pairs per intersection batch (sized so the batch's
# temporaries stay in cache).
_BAND_RAYS = 1 << 20
_BATCH_PAIRS = 1 << 16
# Odd multipliers that spread lattice coordinates over the 32-bit hash.
_HASH_MULTIPLIERS = (0x9E3779B1, 0x85EBCA77, 0xC2B2AE3D)
# Octaves of the bark texture: (frequency, weight); the finest also draws
# the dark fissures.
_BARK_OCTAVES = ((0.3, 0.2), (1.0, 0.5), (2.7, 0.3))
_SOLID_OCTAVES = ((1.0, 0.65), (2.7, 0.35))
# Ranges, in full-scale pixels, of the SAM-like defects: boundary growth into
# the background, reach into a touching foliage clump, reach into a crossing
# branch, and the cell of the smooth field that makes the growth irregular.
_SAM_GROWTH_PX = (2.0, 6.0)
_SAM_FOLIAGE_PX = (15.0, 40.0)
_SAM_OVERLAP_PX = (3.0, 10.0)
_SAM_FIELD_CELL_PX = 40.0
_SAM_HIGH_SCORES = (0.75, 0.98)
_SAM_LOW_SCORES = (0.35, 0.68)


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
        The branch id each SAM-like mask imitates, -1 for a spurious one.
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


# --------------------------------------------------------------------------
# validation




# --------------------------------------------------------------------------
# camera


@dataclass(frozen=True)
class _Camera:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def project(self, points: np.ndarray, origin_x: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        z = points[..., 2]
        return (
            self.fx * (points[..., 0] - origin_x) / z + self.cx,
            self.fy * points[..., 1] / z + self.cy,
        )

    def backproject(self, u: float, v: float, z: float) -> np.ndarray:
        return np.array([(u - self.cx) * z / self.fx, (v - self.cy) * z / self.fy, z])


def _camera(scale: float) -> _Camera:
    return _Camera(
        width=round(_FULL_WIDTH * scale),
        height=round(_FULL_HEIGHT * scale),
        fx=_FULL_FOCAL_PX * scale,
        fy=_FULL_FOCAL_PX * scale,
        cx=_FULL_WIDTH / 2 * scale,
        cy=_FULL_HEIGHT / 2 * scale,
    )


# --------------------------------------------------------------------------
# scene geometry


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _frames(axis: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Rotations (n, 3, 3) whose columns are ``axis``, ``u`` and ``axis x u``.

    ``u`` is ``ref`` made perpendicular to ``axis``; a common ``ref`` keeps
    the angle origin of a gently bending tube continuous from one segment to
    the next, so its bark texture has no seams.
    """
    u = _unit(ref - np.sum(ref * axis, axis=-1, keepdims=True) * axis)
    return np.stack([axis, u, np.cross(axis, u)], axis=-1)


def _perpendicular(v: np.ndarray) -> np.ndarray:
    """A vector perpendicular to each row of ``v`` (n, 3)."""
    return np.cross(v, np.eye(3)[np.argmin(np.abs(v), axis=-1)])


def _random_rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(n, 3, 3)))
    return q * np.sign(np.diagonal(r, axis1=1, axis2=2))[:, None, :]


def _bezier(p0: np.ndarray, p1: np.ndarray, p2: np.ndarray, n: int) -> np.ndarray:
    t = np.linspace(0.0, 1.0, n)[:, None]
    return (1 - t) ** 2 * p0 + 2 * t * (1 - t) * p1 + t**2 * p2


def _image_widths(
    points: np.ndarray, radii: np.ndarray, cam: _Camera
) -> tuple[np.ndarray, np.ndarray]:
    """Image width of a tube at each axis point, and whether it is in frame.

    The silhouette at an axis point P passes near ``P +- r n`` with ``n``
    perpendicular to both the tube axis and the viewing ray; the distance
    between their projections is the width to first order in ``r / |P|``,
    perspective stretch towards the frame edges included.
    """
    tangent = _unit(np.gradient(points, axis=0))
    n = _unit(np.cross(tangent, _unit(points)))
    ua, va = cam.project(points + radii[:, None] * n)
    ub, vb = cam.project(points - radii[:, None] * n)
    u, v = cam.project(points)
    inside = (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
    return np.hypot(ua - ub, va - vb), inside


def _tube_axis(
    p0: np.ndarray,
    p1: np.ndarray,
    p2: np.ndarray,
    cam: _Camera,
    *,
    taper: tuple[float, float],
    width_px: float,
    fit: str,
) -> tuple[np.ndarray, np.ndarray]:
    """Joints and radii of a tapered tube along a quadratic Bezier axis.

    Segments are about 1.75 image widths long: short enough that straight
    cone segments follow the curve, long enough to keep them few. The radius
    profile, linear in the curve parameter from ``taper[0]`` to
    ``taper[1]``, is scaled so that the mean (``fit="mean"``) or the largest
    (``fit="max"``) full-scale image width of the in-frame part is
    ``width_px``.
    """
    u, v = cam.project(_bezier(p0, p1, p2, 65))
    length_px = float(np.sum(np.hypot(np.diff(u), np.diff(v))))
    n_seg = int(np.clip(math.ceil(length_px / (1.75 * width_px)), 4, 48))
    points = _bezier(p0, p1, p2, n_seg + 1)
    profile = np.linspace(taper[0], taper[1], n_seg + 1)
    widths, inside = _image_widths(points, profile, cam)
    widths = widths[inside] if inside.any() else widths
    reference = widths.max() if fit == "max" else widths.mean()
    return points, profile * (width_px / reference)


@dataclass(frozen=True)
class _Geometry:
    """Primitive tables: cones first, then ellipsoids, in one index space.

    Per primitive: its object, shading class, texture seed, and ``look``, the
    float32 rows (see `_LOOK_ROWS`) that shading gathers in one go: texture
    frame (``origin``, ``axis``, ``u``, ``v``), arc length ``s0`` at
    ``origin``, reference radius, texture lengths and amplitude ``tex``,
    base colour, and the normal's inputs (cone slope, ellipsoid ``q``).
    Cones carry 16 points on each of their two mitre ellipses
    (``cone_rim``), ellipsoids a bounding capsule (``cap_*``).
    """

    n_cones: int
    cone_p0: np.ndarray
    cone_p1: np.ndarray
    cone_axis: np.ndarray
    cone_r0: np.ndarray
    cone_r1: np.ndarray
    cone_slope: np.ndarray
    cone_n0: np.ndarray
    cone_n1: np.ndarray
    cone_rim: np.ndarray
    ell_centre: np.ndarray
    ell_q: np.ndarray
    cap_a: np.ndarray
    cap_b: np.ndarray
    cap_r: np.ndarray
    obj: np.ndarray
    shade_class: np.ndarray
    seed: np.ndarray
    look: np.ndarray


_LOOK_ROWS = {
    "origin": slice(0, 3), "axis": slice(3, 6), "u": slice(6, 9), "v": slice(9, 12),
    "s0": 12, "r_ref": 13, "tex": slice(14, 17), "rgb": slice(17, 20), "slope": 20,
    "q": slice(21, 30),
}


class _SceneBuilder:
    """Collects primitives (cone segments and ellipsoids) with their looks."""

    _SURFACE = ("obj", "material", "rgb", "seed", "origin", "axis", "u", "s0", "r_ref", "tex")

    def __init__(self) -> None:
        self.semantic: list[int] = []
        self._cones: dict[str, list[np.ndarray]] = {
            k: [] for k in ("p0", "p1", "r0", "r1", "n0", "n1", *self._SURFACE)
        }
        self._ellipsoids: dict[str, list[np.ndarray]] = {
            k: [] for k in ("centre", "rot", "axes", *self._SURFACE)
        }

    def new_object(self, semantic: int) -> int:
        self.semantic.append(semantic)
        return len(self.semantic) - 1

    @staticmethod
    def _append(store: dict[str, list[np.ndarray]], n: int, **fields: Any) -> None:
        for key, value in fields.items():
            value = np.asarray(value, dtype=np.float64)
            shape = value.shape if value.ndim and value.shape[0] == n else (n, *value.shape)
            store[key].append(np.broadcast_to(value, shape))

    def add_tube(
        self,
        obj: int,
        points: np.ndarray,
        radii: np.ndarray,
        *,
        rgb: tuple[float, ...],
        seed: int,
        tex: tuple[float, float, float],
    ) -> None:
        """A swept circle along a polyline: mitred cone segments plus round ends.

        Each cone segment is cut by the planes through its end joints whose
        normals bisect the neighbouring segment directions, so consecutive
        segments meet along a shared section; spheres close both ends.
        """
        seg = np.diff(points, axis=0)
        length = np.linalg.norm(seg, axis=1)
        axis = seg / length[:, None]
        joint_n = np.concatenate([axis[:1], _unit(axis[:-1] + axis[1:]), axis[-1:]])
        s_cum = np.concatenate([[0.0], np.cumsum(length)])
        frames = _frames(axis, _perpendicular(points[-1:] - points[:1]))
        look = dict(obj=obj, material=_BARK, rgb=rgb, seed=seed, r_ref=radii.mean(), tex=tex)
        self._append(
            self._cones, len(seg), p0=points[:-1], p1=points[1:], r0=radii[:-1], r1=radii[1:],
            n0=joint_n[:-1], n1=joint_n[1:], origin=points[:-1], axis=axis,
            u=frames[:, :, 1], s0=s_cum[:-1], **look,
        )
        ends = frames[[0, -1]]
        self._append(
            self._ellipsoids, 2, centre=points[[0, -1]], rot=ends,
            axes=np.repeat(radii[[0, -1], None], 3, axis=1), origin=points[[0, -1]],
            axis=ends[:, :, 0], u=ends[:, :, 1], s0=s_cum[[0, -1]], **look,
        )

    def add_ellipsoids(
        self,
        obj: int,
        centres: np.ndarray,
        rots: np.ndarray,
        axes: np.ndarray,
        *,
        rgb: np.ndarray | tuple[float, ...],
        seed: int,
        tex: tuple[float, float, float],
    ) -> None:
        """Solid-textured ellipsoids (semi-axes ``axes`` along ``rots``' columns)."""
        self._append(
            self._ellipsoids, len(centres), centre=centres, rot=rots, axes=axes, obj=obj,
            material=_SOLID, rgb=rgb, seed=seed, origin=centres, axis=rots[:, :, 0],
            u=rots[:, :, 1], s0=0.0, r_ref=1.0, tex=tex,
        )

    def build(self) -> _Geometry:
        c = {k: np.concatenate(v) for k, v in self._cones.items()}
        e = {k: np.concatenate(v) for k, v in self._ellipsoids.items()}
        seg = c["p1"] - c["p0"]
        length = np.linalg.norm(seg, axis=1)
        axis = seg / length[:, None]
        # Points on the mitre ellipses: the frustum is their convex hull.
        basis = _frames(axis, _perpendicular(axis))
        phi = np.linspace(0.0, 2 * np.pi, 16, endpoint=False)
        ring = (
            np.cos(phi)[None, :, None] * basis[:, None, :, 1]
            + np.sin(phi)[None, :, None] * basis[:, None, :, 2]
        )
        rims = []
        for p, r, n in ((c["p0"], c["r0"], c["n0"]), (c["p1"], c["r1"], c["n1"])):
            lift = -np.sum(ring * n[:, None], axis=2) / np.sum(axis * n, axis=1)[:, None]
            rims.append(p[:, None] + r[:, None, None] * (ring + lift[..., None] * axis[:, None]))
        # Bounding capsules of the ellipsoids: one with semi-axes a >= b >= c
        # lies within b of its major axis shortened by b at each end.
        rot, axes = e["rot"], e["axes"]
        order = np.argsort(axes, axis=1)
        major = np.take_along_axis(axes, order[:, 2:], 1)[:, 0]
        minor = np.take_along_axis(axes, order[:, 1:2], 1)[:, 0]
        reach = (major - minor)[:, None] * np.take_along_axis(rot, order[:, None, 2:], 2)[:, :, 0]
        look = {k: np.concatenate([c[k], e[k]]) for k in self._SURFACE}
        ell_q = np.transpose(rot, (0, 2, 1)) / axes[:, :, None]
        n_cones, n_all = len(length), len(look["obj"])
        rows = {
            "origin": look["origin"], "axis": look["axis"], "u": look["u"],
            "v": np.cross(look["axis"], look["u"]), "s0": look["s0"], "r_ref": look["r_ref"],
            "tex": look["tex"], "rgb": look["rgb"],
            "slope": np.concatenate([(c["r1"] - c["r0"]) / length, np.zeros(n_all - n_cones)]),
            "q": np.concatenate([np.zeros((n_cones, 9)), ell_q.reshape(-1, 9)]),
        }
        table = np.zeros((30, n_all), np.float32)
        for key, where in _LOOK_ROWS.items():
            table[where] = rows[key].T
        return _Geometry(
            n_cones=len(length),
            cone_p0=c["p0"],
            cone_p1=c["p1"],
            cone_axis=axis,
            cone_r0=c["r0"],
            cone_r1=c["r1"],
            cone_slope=(c["r1"] - c["r0"]) / length,
            cone_n0=c["n0"],
            cone_n1=c["n1"],
            cone_rim=np.concatenate(rims, axis=1),
            ell_centre=e["centre"],
            # q maps an offset from the centre to unit-sphere coordinates.
            ell_q=ell_q,
            cap_a=e["centre"] - reach,
            cap_b=e["centre"] + reach,
            cap_r=minor,
            obj=look["obj"].astype(np.int32),
            shade_class=np.select(
                [np.arange(n_all) < n_cones, look["material"] == _BARK],
                [_CONE_BARK, _CAP_BARK],
                _SOLID_ELLIPSOID,
            ).astype(np.int8),
            seed=look["seed"].astype(np.uint32),
            look=table,
        )


@dataclass(frozen=True)
class _Layout:
    """The built scene: primitives, semantic class per object, the target
    branches' ``(axis joints, radii, thin)`` and (foliage object, branch id)
    contacts."""

    geometry: _Geometry
    semantic: np.ndarray
    tubes: list[tuple[np.ndarray, np.ndarray, bool]]
    touching: list[tuple[int, int]]


def _seed(rng: np.random.Generator) -> int:
    return int(rng.integers(1 << 32))


def _tint(rng: np.random.Generator, base: tuple[float, float, float]) -> tuple[float, ...]:
    return tuple(np.asarray(base) * rng.uniform(0.9, 1.1) * rng.uniform(0.96, 1.04, 3))


def _room(u: float, v: float, angle: float, cam: _Camera, margin: float) -> float:
    """Distance from (u, v) along ``angle`` to the frame shrunk by ``margin``."""
    steps = []
    for pos, d, size in ((u, math.cos(angle), cam.width), (v, math.sin(angle), cam.height)):
        if abs(d) > 1e-9:
            steps.append(((size - margin if d > 0 else margin) - pos) / d)
    return max(0.0, min(steps))


def _pick_joint(
    rng: np.random.Generator, points: np.ndarray, cam: _Camera, span: tuple[float, float]
) -> int:
    """A random in-frame joint (not the last), preferably within ``span`` of the axis."""
    idx = np.arange(len(points) - 1)
    u, v = cam.project(points[:-1])
    margin = 60.0
    ok = (u >= margin) & (u < cam.width - margin) & (v >= margin) & (v < cam.height - margin)
    pref = ok & (idx >= span[0] * len(idx)) & (idx <= span[1] * len(idx))
    pool = idx[pref] if pref.any() else idx[ok] if ok.any() else idx
    return int(rng.choice(pool))


_Tube = tuple[np.ndarray, np.ndarray, bool]


def _trunk_axis(
    rng: np.random.Generator, cam: _Camera, side: float
) -> tuple[np.ndarray, np.ndarray]:
    """A near-vertical trunk 130-150 px wide at 1.75-2 m, on the far side from ``side``."""
    z = rng.uniform(1750.0, 2000.0)
    u = rng.uniform(0.14, 0.26) * cam.width
    u = u if side > 0 else cam.width - u
    lean = rng.uniform(-40.0, 40.0)
    top = cam.backproject(u + lean, -150.0, z - rng.uniform(0.0, 80.0))
    bottom = cam.backproject(u - lean, cam.height + 150.0, z)
    return _tube_axis(
        top, (top + bottom) / 2, bottom, cam, taper=(0.92, 1.08),
        width_px=rng.uniform(130.0, 150.0), fit="mean",
    )


def _thick_branches(
    rng: np.random.Generator,
    cam: _Camera,
    trunk: tuple[np.ndarray, np.ndarray],
    side: float,
    n: int,
) -> list[_Tube]:
    """Thick branches from the trunk axis towards ``side``, 50-95 px wide on average.

    Bases spread evenly up the trunk; the image slope alternates between
    shallow (0-12 deg) and steep (28-40 deg), the steep ones coming
    0.55-0.8 m towards the camera, so each steep branch rises across the
    shallow one above it, in front of it. The axis sags (the Bezier control
    point drops) and the radius tapers from 1.3 to 0.7 times its mean,
    capped so that the base stays inside the trunk.
    """
    top, bottom = trunk[0][0], trunk[0][-1]
    base_cap = 0.8 * trunk[1].min()
    jitter = rng.uniform(-0.15, 0.15, n)
    tubes = []
    for i in range(n):
        base = top + (0.12 + 0.78 * (i + 0.5 + jitter[i]) / n) * (bottom - top)
        ub, vb = cam.project(base)
        steep = i % 2 == 1
        angle = math.radians(rng.uniform(28.0, 40.0) if steep else rng.uniform(0.0, 12.0))
        length = rng.uniform(0.75, 1.05) * (cam.width - ub if side > 0 else ub)
        dz = -rng.uniform(550.0, 800.0) if steep else rng.uniform(-150.0, 120.0)
        tip = cam.backproject(
            ub + side * length * math.cos(angle),
            vb - length * math.sin(angle),
            max(base[2] + dz, 950.0),
        )
        span = np.linalg.norm(tip - base)
        sag = span * np.array([0.0, rng.uniform(0.03, 0.08), rng.uniform(-0.03, 0.03)])
        pts, radii = _tube_axis(
            base, (base + tip) / 2 + sag, tip, cam, taper=(1.3, 0.7),
            width_px=rng.uniform(50.0, 95.0), fit="mean",
        )
        tubes.append((pts, radii * min(1.0, base_cap / radii[0]), False))
    return tubes


def _thin_branches(
    rng: np.random.Generator, cam: _Camera, parents: list[np.ndarray], n: int
) -> list[_Tube]:
    """Thin branches leaving ``parents`` at 35-65 deg in the image, 280-480 px long.

    The radius (tapering 1.2 to 0.8) is fitted so the widest in-frame part
    is 14-22 px at full scale, under the 2 r_e = 30 px that V2's erosion
    deletes.
    """
    tubes = []
    for j in range(n):
        parent = parents[j % len(parents)]
        k = _pick_joint(rng, parent, cam, (0.35, 0.65))
        base = parent[k]
        ub, vb = cam.project(base)
        (u0, u1), (v0, v1) = cam.project(parent[k : k + 2])
        heading = math.atan2(v1 - v0, u1 - u0)
        turn = math.radians(rng.uniform(35.0, 65.0)) * (1.0 if rng.random() < 0.5 else -1.0)
        angle = heading + turn
        if _room(ub, vb, angle, cam, 40.0) < 150.0:
            angle = heading - turn
        length = max(min(rng.uniform(280.0, 480.0), 0.9 * _room(ub, vb, angle, cam, 40.0)), 60.0)
        tip = cam.backproject(
            ub + length * math.cos(angle),
            vb + length * math.sin(angle),
            max(base[2] + rng.uniform(-300.0, 100.0), 900.0),
        )
        sag = np.linalg.norm(tip - base) * np.array([0.0, rng.uniform(0.02, 0.06), 0.0])
        pts, radii = _tube_axis(
            base, (base + tip) / 2 + sag, tip, cam, taper=(1.2, 0.8),
            width_px=rng.uniform(14.0, 22.0), fit="max",
        )
        tubes.append((pts, radii, True))
    return tubes


def _add_foliage(
    b: _SceneBuilder, rng: np.random.Generator, cam: _Camera, tubes: list[_Tube], n: int
) -> list[tuple[int, int]]:
    """Needle clumps touching target branches; returns (clump object, branch id) pairs.

    Each clump is a dark green core ellipsoid (45-75 mm) whose surface
    reaches into the host branch near its outer end, beside or behind it so
    it touches without hiding it, and 150-260 needles (thin ellipsoids,
    90-150 mm long) radiating from it.
    """
    touching = []
    hosts = rng.permutation(len(tubes))
    for c in range(n if tubes else 0):
        host = int(hosts[c % len(tubes)])
        pts, radii, _ = tubes[host]
        k = _pick_joint(rng, pts, cam, (0.55, 0.95))
        step = pts[k + 1 : k + 2] - pts[k : k + 1]
        frame = _frames(_unit(step), _perpendicular(step))[0]
        phi = rng.uniform(0.0, 2 * math.pi)
        offset = math.cos(phi) * frame[:, 1] + math.sin(phi) * frame[:, 2]
        offset = -offset if offset[2] < -0.3 else offset
        core_r = rng.uniform(45.0, 75.0)
        centre = pts[k] + offset * (radii[k] + 0.6 * core_r)
        obj = b.new_object(_FOLIAGE)
        touching.append((obj, host))
        core_axes = core_r * np.array([[1.0, rng.uniform(0.65, 0.9), rng.uniform(0.65, 0.9)]])
        b.add_ellipsoids(
            obj, centre[None], _random_rotations(rng, 1), core_axes,
            rgb=(58.0, 88.0, 42.0), seed=_seed(rng), tex=(9.0, 9.0, 0.45),
        )
        m = int(rng.integers(150, 260))
        dirs = _unit(rng.normal(size=(m, 3)))
        starts = centre + dirs * core_r * rng.uniform(0.2, 0.9, (m, 1))
        needle = _unit(dirs + 0.35 * rng.normal(size=(m, 3)))
        half = rng.uniform(45.0, 75.0, m)
        thick = rng.uniform(1.5, 2.5, m)
        rgb = rng.uniform([55.0, 100.0, 35.0], [90.0, 140.0, 60.0], (m, 3))
        b.add_ellipsoids(
            obj, starts + 0.9 * half[:, None] * needle, _frames(needle, _perpendicular(needle)),
            np.stack([half, thick, thick], 1), rgb=rgb, seed=_seed(rng), tex=(6.0, 6.0, 0.15),
        )
    return touching


def _add_far_trees(b: _SceneBuilder, rng: np.random.Generator, cam: _Camera, n: int) -> None:
    """Dark trees 4-10 m away: a vertical trunk and a crown of 9-13 blobs."""
    for _ in range(n):
        z = rng.uniform(4000.0, 10000.0)
        u = rng.uniform(0.04, 0.96) * cam.width
        obj = b.new_object(_FAR_TREE)
        top = cam.backproject(u, -100.0, z)
        bottom = cam.backproject(u + rng.uniform(-30.0, 30.0), cam.height + 100.0, z)
        pts, radii = _tube_axis(
            top, (top + bottom) / 2, bottom, cam, taper=(0.9, 1.1),
            width_px=rng.uniform(220.0, 400.0) * _FULL_FOCAL_PX / z, fit="mean",
        )
        rgb = _tint(rng, (70.0, 62.0, 56.0))
        b.add_tube(obj, pts, radii, rgb=rgb, seed=_seed(rng), tex=(60.0, 15.0, 0.4))
        # The crown spans 140-280 px in the full-scale image.
        crown_r = rng.uniform(70.0, 140.0) * z / _FULL_FOCAL_PX
        crown_v = rng.uniform(0.05, 0.45) * cam.height
        crown = cam.backproject(u + rng.uniform(-80.0, 80.0), crown_v, z)
        m = int(rng.integers(9, 14))
        ball = _unit(rng.normal(size=(m, 3))) * rng.uniform(0.0, 0.6, (m, 1)) ** (1 / 3)
        b.add_ellipsoids(
            obj, crown + crown_r * ball, _random_rotations(rng, m),
            crown_r * rng.uniform(0.3, 0.5, (m, 3)), rgb=_tint(rng, (34.0, 52.0, 40.0)),
            seed=_seed(rng), tex=(60.0, 60.0, 0.45),
        )


def _layout(
    rng: np.random.Generator, *, n_thick: int, n_thin: int, n_foliage: int, n_far_trees: int
) -> _Layout:
    """Place the scene in millimetres, planned in the full-scale image.

    The trunk stands on one side, the branches reach across the open side.
    Geometry does not depend on the render scale.
    """
    cam = _camera(1.0)
    side = 1.0 if rng.random() < 0.5 else -1.0
    trunk = _trunk_axis(rng, cam, side)
    tubes = _thick_branches(rng, cam, trunk, side, n_thick)
    parents = [pts for pts, _, _ in tubes] or [trunk[0]]
    tubes += _thin_branches(rng, cam, parents, n_thin)
    b = _SceneBuilder()
    # Targets first, so that their object ids are the branch ids 0..K-1.
    for pts, radii, _ in tubes:
        b.add_tube(
            b.new_object(_BRANCH), pts, radii, rgb=_tint(rng, (122.0, 104.0, 88.0)),
            seed=_seed(rng), tex=(16.0, 4.5, 0.42),
        )
    b.add_tube(
        b.new_object(_TRUNK), *trunk, rgb=_tint(rng, (112.0, 104.0, 96.0)),
        seed=_seed(rng), tex=(40.0, 8.0, 0.5),
    )
    touching = _add_foliage(b, rng, cam, tubes, n_foliage)
    _add_far_trees(b, rng, cam, n_far_trees)
    return _Layout(b.build(), np.asarray(b.semantic, dtype=np.uint8), tubes, touching)


# --------------------------------------------------------------------------
# procedural texture


def _value_noise(
    coords: list[np.ndarray], seed: np.ndarray, period: np.ndarray | None = None
) -> np.ndarray:
    """Lattice value noise [Ebe03]_ in [0, 1) at points given per axis.

    Each integer lattice point gets a pseudo-random value, a 32-bit
    xorshift-multiply hash of the point and the uint32 ``seed``; values are
    blended with the smoothstep weight ``w = f^2 (3 - 2 f)`` of each
    fractional part ``f``, which makes the field C1. With ``period`` the last
    coordinate must lie in ``[0, period]`` and its lattice index wraps, so a
    coordinate running once around a tube closes up.
    """
    cells, weights = [], []
    for i, x in enumerate(coords):
        floor = np.floor(x)
        f = (x - floor).astype(np.float32)
        w = f * f * (3.0 - 2.0 * f)
        lo = floor.astype(np.int32)
        hi = lo + 1
        if period is not None and i == len(coords) - 1:
            lo = np.where(lo >= period, lo - period, lo)
            hi = np.where(hi >= period, hi - period, hi)
        mult = np.uint32(_HASH_MULTIPLIERS[i])
        cells.append((lo.view(np.uint32) * mult, hi.view(np.uint32) * mult))
        weights.append((1.0 - w, w))
    out = np.zeros(f.shape, np.float32)
    for corner in itertools.product((0, 1), repeat=len(coords)):
        h = seed
        weight = None
        for i, bit in enumerate(corner):
            h = h ^ cells[i][bit]
            weight = weights[i][bit] if weight is None else weight * weights[i][bit]
        h = (h ^ (h >> np.uint32(16))) * np.uint32(0x7FEB352D)
        h = (h ^ (h >> np.uint32(15))) * np.uint32(0x846CA68B)
        h ^= h >> np.uint32(16)
        out += weight * (h >> np.uint32(8)).astype(np.float32)
    return out * np.float32(2.0**-24)


def _albedo(look: np.ndarray, seed: np.ndarray, w: list[np.ndarray], *, bark: bool) -> np.ndarray:
    """Surface colour (3, n) at offsets ``w`` from the texture origins.

    Bark: arc length ``s = s0 + w . a`` along the tube and the angle
    ``theta`` around it, on a lattice of ``tex[0]`` mm along and
    ``N = round(2 pi r_ref / tex[1])`` cells around (wrapping), so the
    pattern is fixed to the surface, identical in both views, and streaked
    along the axis like fissured bark. Solid: ``w`` on a cubic lattice of
    ``tex[0]`` mm. Octave sums of value noise ``n`` modulate the base colour
    by ``1 + tex[2] (2 n - 1)``; bark's finest octave also darkens fissures.
    """
    tex = look[_LOOK_ROWS["tex"]]
    n = np.zeros(len(seed), np.float32)
    if bark:
        a, u, v = (look[_LOOK_ROWS[k]] for k in ("axis", "u", "v"))
        along = (w[0] * a[0] + w[1] * a[1] + w[2] * a[2] + look[_LOOK_ROWS["s0"]]) / tex[0]
        turns = np.arctan2(
            w[0] * v[0] + w[1] * v[1] + w[2] * v[2], w[0] * u[0] + w[1] * u[1] + w[2] * u[2]
        ) * np.float32(1 / (2 * np.pi))
        turns += turns < 0
        cells_around = np.float32(2 * np.pi) * look[_LOOK_ROWS["r_ref"]] / tex[1]
        for o, (freq, weight) in enumerate(_BARK_OCTAVES):
            period = np.maximum(np.rint(cells_around * freq).astype(np.int32), 3)
            finest = _value_noise([along * freq, turns * period], seed + np.uint32(o), period)
            n += weight * finest
        fissure = np.clip((finest - 0.25) / 0.2, 0.0, 1.0)
        fissure = 0.6 + 0.4 * fissure * fissure * (3 - 2 * fissure)
        factor = (1.0 + tex[2] * (2.0 * n - 1.0)) * fissure
    else:
        q = [c / tex[0] for c in w]
        for o, (freq, weight) in enumerate(_SOLID_OCTAVES):
            n += weight * _value_noise([c * freq for c in q], seed + np.uint32(o))
        factor = 1.0 + tex[2] * (2.0 * n - 1.0)
    return look[_LOOK_ROWS["rgb"]] * factor


def _sky(cam: _Camera) -> np.ndarray:
    """Sky colour (H, W, 3) float32 as a function of the ray direction only.

    Both cameras look the same way, so the sky is identical in the two views
    (zero disparity, as at infinity). A blue-white vertical gradient plus
    faint clouds from stretched value noise; smooth enough that one sample
    per pixel suffices.
    """
    xt = ((np.arange(cam.width) - cam.cx) / cam.fx).astype(np.float32)
    yt = ((np.arange(cam.height) - cam.cy) / cam.fy).astype(np.float32)
    gx, gy = np.meshgrid(xt, yt)
    seed = np.full(gx.shape, 7, dtype=np.uint32)
    n = 0.65 * _value_noise([gx * 3.2, gy * 6.5], seed)
    n += 0.35 * _value_noise([gx * 9.9, gy * 20.0], seed + np.uint32(1))
    cloud = np.clip((n - 0.5) / 0.3, 0.0, 1.0)[..., None]
    g = np.clip(0.5 + gy * (_FULL_FOCAL_PX / _FULL_HEIGHT), 0.0, 1.0)[..., None]
    base = (1 - g) * np.array([158.0, 193.0, 236.0]) + g * np.array([222.0, 233.0, 246.0])
    return (base + 0.45 * cloud * (np.array([248.0, 249.0, 251.0]) - base)).astype(np.float32)


# --------------------------------------------------------------------------
# ray casting


def _cone_table(g: _Geometry, origin: np.ndarray) -> np.ndarray:
    """Per-view parameters (17, Nc) of the ray-cone test, rows as in `_hit_cones`."""
    a, k = g.cone_axis, g.cone_slope
    m = origin - g.cone_p0
    md = np.sum(m * a, axis=1)
    perp = m - md[:, None] * a
    rho0 = g.cone_r0 + k * md
    cc = np.sum(perp * perp, axis=1) - rho0**2
    # Neighbouring tapered segments' mitre sections differ by a sliver
    # (taper times bend, ~0.05 mm) that rays could slip through: each
    # segment reaches `_MITRE_OVERLAP` of the radius past its mitre planes.
    e0 = np.sum(m * g.cone_n0, axis=1) + _MITRE_OVERLAP * g.cone_r0
    e1 = np.sum((origin - g.cone_p1) * g.cone_n1, axis=1) - _MITRE_OVERLAP * g.cone_r1
    return np.vstack([a.T, perp.T, rho0, cc, k, g.cone_n0.T, e0, g.cone_n1.T, e1])


def _hit_cones(p: np.ndarray, dx: np.ndarray, dy: np.ndarray) -> np.ndarray:
    """Nearest hit ``t`` of rays ``O + t D``, ``D = (dx, dy, 1)``, with mitred cones.

    A point X = O + t D is on the cone of axis a through P0 with radius
    ``rho(s) = r0 + k s`` at ``s = (X - P0) . a`` when
    ``|m_perp + t D_perp|^2 = (rho0 + t rho1)^2``, with ``m = O - P0``,
    ``_perp`` the part orthogonal to a, ``rho0 = r0 + k m . a`` and
    ``rho1 = k D . a`` [Pha16]_: ``A t^2 + 2 B t + C = 0`` with
    ``A = |D_perp|^2 - rho1^2``, ``B = m_perp . D - rho0 rho1`` and
    ``C = |m_perp|^2 - rho0^2``. The entry root ``(-B - sqrt(B^2 - AC)) / A``
    counts if ``A > 0``, ``t > 0``, ``rho > 0`` (the right nappe) and X lies
    between the two mitre planes. Exit roots are never visible: tubes are
    closed and the camera is outside them. ``inf`` where nothing counts.
    """
    ax, ay, az, px, py, pz, rho0, cc, k, n0x, n0y, n0z, e0, n1x, n1y, n1z, e1 = p
    dd = ax * dx + ay * dy + az
    rho1 = k * dd
    a = dx * dx + dy * dy + 1.0 - dd * dd - rho1 * rho1
    bh = px * dx + py * dy + pz - rho0 * rho1
    with np.errstate(invalid="ignore", divide="ignore"):
        t = (-bh - np.sqrt(bh * bh - a * cc)) / a
    ok = (a > 0) & (t > 0) & (rho0 + rho1 * t > 0)
    ok &= (e0 + (n0x * dx + n0y * dy + n0z) * t >= 0) & (e1 + (n1x * dx + n1y * dy + n1z) * t < 0)
    return np.where(ok, t, np.inf)


def _ellipsoid_table(g: _Geometry, origin: np.ndarray) -> np.ndarray:
    """Per-view parameters (13, Ne) of the ray-ellipsoid test."""
    mq = np.einsum("nij,nj->ni", g.ell_q, origin - g.ell_centre)
    return np.vstack([g.ell_q.reshape(-1, 9).T, mq.T, np.sum(mq * mq, axis=1) - 1.0])


def _hit_ellipsoids(p: np.ndarray, dx: np.ndarray, dy: np.ndarray) -> np.ndarray:
    """Nearest hit ``t`` of rays with ellipsoids, ``inf`` for a miss.

    In unit-sphere coordinates ``y = q (X - c)`` the ray is
    ``m' + t D'`` (``m' = q (O - c)``, ``D' = q D``) and the hit solves
    ``|m' + t D'|^2 = 1`` [Pha16]_; the camera lies outside every ellipsoid,
    so the smaller root is the visible one.
    """
    q, mq, cq = p[:9], p[9:12], p[12]
    d = [q[3 * i] * dx + q[3 * i + 1] * dy + q[3 * i + 2] for i in range(3)]
    a = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
    bh = mq[0] * d[0] + mq[1] * d[1] + mq[2] * d[2]
    disc = bh * bh - a * cq
    with np.errstate(invalid="ignore"):
        t = (-bh - np.sqrt(disc)) / a
    return np.where((disc >= 0) & (t > 0), t, np.inf)


def _rectangles(g: _Geometry, cam: _Camera, origin_x: float, s: int) -> np.ndarray:
    """Oriented image rectangles (8, N) holding each primitive's image.

    Rows ``ax, ay, ex, ey, l0, l1, m0, m1`` in sub-sample units: the points
    ``A + l e + m e_perp`` with ``l`` in ``[l0, l1]`` and ``m`` in
    ``[m0, m1]``, ``e`` the unit image direction of the primitive's axis.

    A mitred cone segment is the convex hull of its two end ellipses; its
    image is the hull of theirs, bounded by 16 points on each, which fall
    short of the ellipse by at most ``1 - cos(pi / 16)`` < 2 % of its size;
    5 % of slack covers that and the 2 % mitre overlap. An ellipsoid lies in
    a capsule (points within ``rho`` of a segment AB), the hull of two balls;
    a ball of radius ``rho`` at C projects within
    ``R = f rho sqrt(1 + x~^2 + y~^2) / (C_z - rho)`` of C's image
    (``x~, y~ = C_x / C_z, C_y / C_z``; the projection Jacobian's norm), so
    the image lies within ``R`` of the projected segment. One sub-sample of
    margin absorbs rounding and the tapered cones' bulge past the mitre
    points.
    """
    offset = np.array([origin_x, 0.0, 0.0])
    nc = g.n_cones
    a = np.concatenate([g.cone_p0, g.cap_a])
    b = np.concatenate([g.cone_p1, g.cap_b])
    au, av = cam.project(a, origin_x)
    bu, bv = cam.project(b, origin_x)
    e = np.stack([bu - au, bv - av])
    length = np.hypot(*e)
    e = np.where(length > 1e-9, e / np.maximum(length, 1e-300), np.array([[1.0], [0.0]]))
    # Cones: extents of the projected rim points along e and across it.
    ru, rv = cam.project(g.cone_rim, origin_x)
    du, dv = ru - au[:nc, None], rv - av[:nc, None]
    along = du * e[0, :nc, None] + dv * e[1, :nc, None]
    across = dv * e[0, :nc, None] - du * e[1, :nc, None]
    slack = 0.05 * np.max(np.abs(across), axis=1)
    # Ellipsoids: the capsule bound.
    ends = np.stack([g.cap_a, g.cap_b]) - offset
    slope2 = (ends[..., 0] ** 2 + ends[..., 1] ** 2) / ends[..., 2] ** 2
    reach = max(cam.fx, cam.fy) * g.cap_r * np.sqrt(1.0 + slope2) / (ends[..., 2] - g.cap_r)
    reach = reach.max(axis=0)
    lo_l = np.concatenate([along.min(axis=1) - slack, -reach])
    hi_l = np.concatenate([along.max(axis=1) + slack, length[nc:] + reach])
    lo_m = np.concatenate([across.min(axis=1) - slack, -reach])
    hi_m = np.concatenate([across.max(axis=1) + slack, reach])
    margin = 1.0
    return np.vstack(
        [
            (au + 0.5) * s - 0.5, (av + 0.5) * s - 0.5, e[0], e[1],
            lo_l * s - margin, hi_l * s + margin, lo_m * s - margin, hi_m * s + margin,
        ]
    )


def _row_spans(rect: np.ndarray, row: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Sub-sample columns ``[x0, x1)`` of rectangles ``rect`` (8, n) on ``row``.

    On a row y the conditions ``l0 <= (x - ax) ex + (y - ay) ey <= l1`` and
    ``m0 <= (y - ay) ex - (x - ax) ey <= m1`` are each an interval of x, or
    no condition where the coefficient of x vanishes (the row range already
    enforces it).
    """
    ax, ay, ex, ey, l0, l1, m0, m1 = rect
    dy = row - ay
    lo = np.full(row.shape, -np.inf)
    hi = np.full(row.shape, np.inf)
    for coef, low, high in ((ex, l0 - dy * ey, l1 - dy * ey), (-ey, m0 - dy * ex, m1 - dy * ex)):
        live = np.abs(coef) > 1e-9
        c = np.where(live, coef, 1.0)
        first, second = low / c, high / c
        lo = np.where(live, np.maximum(lo, np.minimum(first, second)), lo)
        hi = np.where(live, np.minimum(hi, np.maximum(first, second)), hi)
    x0 = np.clip(np.ceil(ax + lo), 0, size).astype(np.int64)
    x1 = np.clip(np.floor(ax + hi) + 1, 0, size).astype(np.int64)
    return x0, np.maximum(x1, x0)


def _batches(counts: np.ndarray) -> Iterator[slice]:
    """Consecutive runs of primitives holding about `_BATCH_PAIRS` candidates."""
    ends = np.cumsum(counts)
    start = 0
    while start < len(counts):
        before = ends[start - 1] if start else 0
        stop = max(int(np.searchsorted(ends, before + _BATCH_PAIRS, side="right")), start + 1)
        yield slice(start, stop)
        start = stop


def _cast_band(
    kinds: list[tuple[Callable[..., np.ndarray], np.ndarray, np.ndarray, int]],
    ys: tuple[int, int],
    xt: np.ndarray,
    yt: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Z-buffer of one band of sub-sample rows: nearest ``t`` and primitive.

    Each primitive is tested only against the sub-samples of its image
    rectangle, row span by row span, all primitives of one kind at once:
    candidate pairs are laid out primitive by primitive so per-primitive
    parameters expand with ``np.repeat``. ``np.minimum.at`` keeps the
    nearest hit per sub-sample.
    """
    ys0, ys1 = ys
    ws = len(xt)
    zbuf = np.full((ys1 - ys0) * ws, np.inf)
    zid = np.full((ys1 - ys0) * ws, -1, dtype=np.int32)
    for hit, table, rect, first in kinds:
        ay, ex, ey, l0, l1, m0, m1 = rect[1:]
        corner_y = [ay + l * ey + m * ex for l in (l0, l1) for m in (m0, m1)]
        y0 = np.clip(np.ceil(np.minimum.reduce(corner_y)), ys0, ys1).astype(np.int64)
        y1 = np.clip(np.floor(np.maximum.reduce(corner_y)) + 1, ys0, ys1).astype(np.int64)
        (sel,) = np.nonzero(y1 > y0)
        n_rows = (y1 - y0)[sel]
        row_start = np.cumsum(n_rows) - n_rows
        owner = np.repeat(np.arange(len(sel)), n_rows)
        row = y0[sel][owner] + np.arange(len(owner)) - row_start[owner]
        x0, x1 = _row_spans(rect[:, sel][:, owner], row, ws)
        span = x1 - x0
        per_prim = np.bincount(owner, weights=span, minlength=len(sel)).astype(np.int64)
        for part in _batches(per_prim):
            rows = slice(row_start[part.start], row_start[part.stop - 1] + n_rows[part.stop - 1])
            cnt = span[rows]
            own = np.repeat(np.arange(len(cnt)), cnt)
            xs = x0[rows][own] + np.arange(len(own)) - np.repeat(np.cumsum(cnt) - cnt, cnt)
            yrow = row[rows][own]
            idx = sel[part]
            t = hit(np.repeat(table[:, idx], per_prim[part], axis=1), xt[xs], yt[yrow])
            (ok,) = np.nonzero(np.isfinite(t))
            flat = (yrow[ok] - ys0) * ws + xs[ok]
            t, prim = t[ok], sel[owner[rows][own[ok]]] + first
            np.minimum.at(zbuf, flat, t)
            win = t <= zbuf[flat]
            zid[flat[win]] = prim[win]
    return zbuf, zid


def _expand_runs(table: np.ndarray, prim: np.ndarray) -> np.ndarray:
    """``table[:, prim]``, faster for the long runs of equal ids that raster order gives."""
    starts = np.flatnonzero(np.concatenate([[True], prim[1:] != prim[:-1]]))
    return np.repeat(table[:, prim[starts]], np.diff(np.append(starts, len(prim))), axis=1)


def _shade(
    g: _Geometry,
    cls: int,
    origin_x: float,
    prim: np.ndarray,
    t: np.ndarray,
    dx: np.ndarray,
    dy: np.ndarray,
) -> np.ndarray:
    """Lambertian colour (n, 3) of hits on primitives of one shading class.

    ``albedo (ambient + diffuse max(0, n . L))``. The cone normal tilts
    against the taper, ``n ~ r_hat - k a``; the ellipsoid normal is the
    gradient ``q^T q (X - c)``. Works in batches of `_BATCH_PAIRS` hits so
    the float32 temporaries stay in cache.
    """
    out = np.empty((len(prim), 3), np.float32)
    for start in range(0, len(prim), _BATCH_PAIRS):
        part = slice(start, start + _BATCH_PAIRS)
        p, tp = prim[part], t[part]
        look = _expand_runs(g.look, p)
        o = look[_LOOK_ROWS["origin"]]
        w = [
            (origin_x + tp * dx[part]).astype(np.float32) - o[0],
            (tp * dy[part]).astype(np.float32) - o[1],
            tp.astype(np.float32) - o[2],
        ]
        if cls == _CONE_BARK:
            a, k = look[_LOOK_ROWS["axis"]], look[_LOOK_ROWS["slope"]]
            wa = w[0] * a[0] + w[1] * a[1] + w[2] * a[2]
            radial = [w[i] - wa * a[i] for i in range(3)]
            inv = 1.0 / np.sqrt(radial[0] ** 2 + radial[1] ** 2 + radial[2] ** 2)
            normal = [radial[i] * inv - k * a[i] for i in range(3)]
        else:
            q = look[_LOOK_ROWS["q"]]
            local = [q[3 * i] * w[0] + q[3 * i + 1] * w[1] + q[3 * i + 2] * w[2] for i in range(3)]
            normal = [q[i] * local[0] + q[3 + i] * local[1] + q[6 + i] * local[2] for i in range(3)]
        cos = (_LIGHT[0] * normal[0] + _LIGHT[1] * normal[1] + _LIGHT[2] * normal[2]) / np.sqrt(
            normal[0] ** 2 + normal[1] ** 2 + normal[2] ** 2
        )
        light = _AMBIENT + _DIFFUSE * np.maximum(cos, 0.0)
        seed = _expand_runs(g.seed[None], p)[0]
        out[part] = (_albedo(look, seed, w, bark=cls != _SOLID_ELLIPSOID) * light).T
    return out


@dataclass(frozen=True)
class _View:
    colour: np.ndarray
    depth: np.ndarray
    obj: np.ndarray
    labels: np.ndarray | None


def _render_view(
    g: _Geometry, cam: _Camera, origin_x: float, s: int, sky: np.ndarray, n_targets: int
) -> _View:
    """Ray cast one view with s x s sub-samples per pixel, in row bands.

    Sub-sample ``(i, j)`` of pixel ``(u, v)`` looks through
    ``(u + (j + 1/2)/s - 1/2, v + (i + 1/2)/s - 1/2)``; the pixel colour is
    their mean (a box filter). For odd ``s`` the central sub-sample passes
    through the pixel centre: its hit gives the pixel's depth and object.
    With ``n_targets``, ``labels`` holds the target covering at least half
    of the pixel's sub-samples, -1 where none does.
    """
    width, height = cam.width, cam.height
    ws = width * s
    origin = np.array([origin_x, 0.0, 0.0])
    xt = ((np.arange(ws) + 0.5) / s - 0.5 - cam.cx) / cam.fx
    yt = ((np.arange(height * s) + 0.5) / s - 0.5 - cam.cy) / cam.fy
    rect = _rectangles(g, cam, origin_x, s)
    nc = g.n_cones
    kinds = [
        (_hit_cones, _cone_table(g, origin), rect[:, :nc], 0),
        (_hit_ellipsoids, _ellipsoid_table(g, origin), rect[:, nc:], nc),
    ]
    colour = np.empty((height, width, 3), np.float32)
    depth = np.empty((height, width))
    obj = np.empty((height, width), np.int32)
    labels = np.full((height, width), -1, np.int32) if n_targets else None
    need = (s * s + 1) // 2
    band = max(1, _BAND_RAYS // (ws * s))
    mid = s // 2
    for r0 in range(0, height, band):
        r1 = min(height, r0 + band)
        h = r1 - r0
        zbuf, zid = _cast_band(kinds, (r0 * s, r1 * s), xt, yt)
        sub = np.repeat(np.repeat(sky[r0:r1], s, axis=0), s, axis=1).reshape(-1, 3)
        (hit,) = np.nonzero(zid >= 0)
        cls = g.shade_class[zid[hit]]
        for kind in (_CONE_BARK, _CAP_BARK, _SOLID_ELLIPSOID):
            mine = hit[cls == kind]
            sub[mine] = _shade(
                g, kind, origin_x, zid[mine], zbuf[mine], xt[mine % ws], yt[r0 * s + mine // ws]
            )
        # INTER_AREA at an integer factor is the exact s x s block mean.
        colour[r0:r1] = cv2.resize(
            sub.reshape(h * s, ws, 3), (width, h), interpolation=cv2.INTER_AREA
        )
        zbuf, zid = zbuf.reshape(h * s, ws), zid.reshape(h * s, ws)
        obj_sub = np.where(zid >= 0, g.obj[zid], -1)
        depth[r0:r1] = zbuf[mid::s, mid::s]
        obj[r0:r1] = obj_sub[mid::s, mid::s]
        if labels is not None:
            lab = np.where((obj_sub >= 0) & (obj_sub < n_targets), obj_sub, n_targets)
            lab = lab.reshape(h, s, width, s).transpose(0, 2, 1, 3).reshape(h * width, s * s)
            key = lab + (n_targets + 1) * np.arange(h * width)[:, None]
            counts = np.bincount(key.ravel(), minlength=h * width * (n_targets + 1))
            counts = counts.reshape(h * width, n_targets + 1)[:, :n_targets]
            best = np.argmax(counts, axis=1)
            ok = counts[np.arange(h * width), best] >= need
            labels[r0:r1] = np.where(ok, best, -1).reshape(h, width)
    return _View(colour, depth, obj, labels)


# --------------------------------------------------------------------------
# SAM-like masks


def _smooth_field(rng: np.random.Generator, shape: tuple[int, int], cell: float) -> np.ndarray:
    """Random field in [0, 1] varying over about ``cell`` pixels."""
    grid = rng.random((math.ceil(shape[0] / cell) + 2, math.ceil(shape[1] / cell) + 2))
    return np.clip(cv2.resize(grid, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC), 0.0, 1.0)


def _imitate_sam(
    instance_masks: np.ndarray,
    obj: np.ndarray,
    semantic: np.ndarray,
    touching: list[tuple[int, int]],
    *,
    scale: float,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Imperfect masks with the error families of [Lin26]_'s Introduction.

    Each visible branch k gets ``M_k`` = its true mask, plus background (sky
    or far-tree) pixels within a growth distance that wanders smoothly
    between 2 px and a per-mask maximum in 4-6 px, plus the pixels of each
    foliage clump touching it within 15-40 px, plus the pixels of any
    adjoining branch within 3-10 px of it (so both masks at a crossing claim
    them); scores in 0.75-0.98. Then two masks the ``s_k > 0.7`` filter must
    drop: the most visible foliage clump (id -1) and a duplicate of half of
    one branch's mask (its id), scores 0.35-0.68. Distances are full-scale
    pixels times ``scale``, at least one pixel, so they keep their ratio to
    the paper's r_e = 15 px at any scale.
    """
    height, width = semantic.shape

    def px(full: float) -> float:
        return max(1.0, full * scale)

    background = (semantic == _SKY) | (semantic == _FAR_TREE)
    masks, scores, ids = [], [], []
    for k, inst in enumerate(instance_masks):
        rows, cols = np.nonzero(inst)
        if not len(rows):
            continue
        lo = px(_SAM_GROWTH_PX[0])
        grow = px(rng.uniform(sum(_SAM_GROWTH_PX) / 2, _SAM_GROWTH_PX[1]))
        reach_f, reach_o = px(rng.uniform(*_SAM_FOLIAGE_PX)), px(rng.uniform(*_SAM_OVERLAP_PX))
        pad = math.ceil(max(grow, reach_f, reach_o)) + 2
        box = (
            slice(max(rows.min() - pad, 0), min(rows.max() + pad + 1, height)),
            slice(max(cols.min() - pad, 0), min(cols.max() + pad + 1, width)),
        )
        crop = inst[box]
        dist = cv2.distanceTransform((~crop).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        reach_g = lo + (grow - lo) * _smooth_field(rng, crop.shape, px(_SAM_FIELD_CELL_PX))
        mask = crop | ((dist <= reach_g) & background[box])
        for clump, host in touching:
            if host == k:
                mask |= (obj[box] == clump) & (dist <= reach_f)
        for j, other in enumerate(instance_masks):
            if j != k and (other[box] & (dist <= 1.5)).any():
                mask |= other[box] & (dist <= reach_o)
        full = np.zeros((height, width), bool)
        full[box] = mask
        masks.append(full)
        scores.append(rng.uniform(*_SAM_HIGH_SCORES))
        ids.append(k)

    if masks:
        pick = int(rng.integers(len(masks)))
        rows, cols = np.nonzero(masks[pick])
        centred = np.stack([rows, cols], 1) - np.array([rows.mean(), cols.mean()])
        major = np.linalg.eigh(centred.T @ centred)[1][:, -1]
        keep = centred @ major > 0
        half = np.zeros((height, width), bool)
        half[rows[keep], cols[keep]] = True
        masks.append(half)
        scores.append(rng.uniform(*_SAM_LOW_SCORES))
        ids.append(ids[pick])
    sizes = [np.count_nonzero(obj == clump) for clump, _ in touching]
    if sizes and max(sizes):
        blob = (obj == touching[int(np.argmax(sizes))][0]).astype(np.uint8)
        masks.append(cv2.dilate(blob, np.ones((3, 3), np.uint8)).astype(bool))
        scores.append(rng.uniform(*_SAM_LOW_SCORES))
        ids.append(-1)

    order = rng.permutation(len(masks))
    stack = np.stack(masks)[order] if masks else np.zeros((0, height, width), bool)
    return stack, np.asarray(scores, np.float32)[order], np.asarray(ids, np.int64)[order]


# --------------------------------------------------------------------------
# public entry point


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
    paper's r_e = 15 px.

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
    cam = _camera(scale)
    if min(cam.width, cam.height) < 8:
        raise ValueError(f"scale must give an image at least 8 px high, got scale={scale}")

    scene_rng, left_rng, right_rng, sam_rng = (
        np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(4)
    )
    layout = _layout(
        scene_rng, n_thick=n_thick, n_thin=n_thin, n_foliage=n_foliage, n_far_trees=n_far_trees
    )
    n_targets = len(layout.tubes)
    sky = _sky(cam)

    def sensor(view: _View, rng: np.random.Generator) -> np.ndarray:
        noise = rng.normal(0.0, noise_sigma, view.colour.shape) if noise_sigma else 0.0
        return np.clip(np.rint(view.colour + noise), 0, 255).astype(np.uint8)

    def view(baseline: float, labelled: int, rng: np.random.Generator) -> tuple[_View, np.ndarray]:
        rendered = _render_view(layout.geometry, cam, baseline, supersample, sky, labelled)
        return rendered, sensor(rendered, rng)

    # the two views share nothing but read-only geometry, and NumPy releases the GIL in its large
    # loops: rendered side by side, the pair takes little more than one view on two cores
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(2) as pool:
        right_job = pool.submit(view, _BASELINE_MM, 0, right_rng)
        left, left_image = view(0.0, n_targets, left_rng)
        right, right_image = right_job.result()

    def nan_for_sky(depth: np.ndarray) -> np.ndarray:
        return np.where(np.isfinite(depth), depth, np.nan).astype(np.float32)

    depth = nan_for_sky(left.depth)
    assert left.labels is not None
    instance = left.labels[None] == np.arange(n_targets)[:, None, None]
    semantic = np.where(left.obj >= 0, layout.semantic[left.obj], _SKY).astype(np.uint8)
    sam_masks, sam_scores, sam_ids = _imitate_sam(
        instance, left.obj, semantic, layout.touching, scale=scale, rng=sam_rng
    )
    branches = []
    for k, (pts, radii, thin) in enumerate(layout.tubes):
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
    )
