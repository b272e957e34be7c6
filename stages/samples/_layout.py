"""The scene's geometry: a trunk, thick and thin tapering branches, foliage and far trees, laid out
from a seed as tubes (cone segments) and ellipsoids in the left camera's frame (millimetres), each
primitive with its semantic class and its shading class."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from stages.samples._camera import _FULL_FOCAL_PX, _Camera, _camera

__all__ = ["SEMANTIC_CLASSES"]


#: Codes of :attr:`ForestScene.semantic`.
SEMANTIC_CLASSES: dict[str, int] = {"sky": 0, "branch": 1, "trunk": 2, "foliage": 3, "far_tree": 4}


_SKY, _BRANCH, _TRUNK, _FOLIAGE, _FAR_TREE = SEMANTIC_CLASSES.values()


# Texture kinds: bark is a function of (arc length, angle around the axis),
# so it stays fixed to a bending, tapering tube; solid of the 3-D position.
_BARK, _SOLID = 0, 1


# Shading classes, each shaded in one pass: bark cones, bark end caps
# (ellipsoids), solid ellipsoids.
_CONE_BARK, _CAP_BARK, _SOLID_ELLIPSOID = 0, 1, 2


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


def _image_widths(points: np.ndarray, radii: np.ndarray, cam: _Camera) -> tuple[np.ndarray, np.ndarray]:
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
    inside = (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height) & (points[:, 2] > 0)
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
    # world-from-camera rotation of a scene seen from a moved camera (see `stages.samples._flight`): the
    # solid texture is a lattice of world coordinates, so that it stays fixed to the surface
    texture_rotation: np.ndarray | None = None

    def moved(self, rotation: np.ndarray, centre: np.ndarray, *, near_mm: float) -> "_Geometry":
        """These primitives in the coordinates of a camera at ``centre`` whose axes are ``rotation``'s columns.

        Points map as ``(X - centre) @ rotation``, directions as ``d @
        rotation``; an ellipsoid's ``q`` (offset to unit sphere) becomes ``q
        @ rotation``. Primitives with a point nearer than ``near_mm`` to the
        camera plane are left out (the renderer's image bounds assume every
        primitive in front of the camera).
        """
        rotation = np.asarray(rotation, np.float64)

        def point(x: np.ndarray) -> np.ndarray:
            return (x - centre) @ rotation

        p0, p1, rim = point(self.cone_p0), point(self.cone_p1), point(self.cone_rim)
        cap_a, cap_b = point(self.cap_a), point(self.cap_b)
        keep_cones = (p0[:, 2] > near_mm) & (p1[:, 2] > near_mm) & (rim[..., 2] > near_mm).all(axis=1)
        keep_ells = (np.minimum(cap_a[:, 2], cap_b[:, 2]) - self.cap_r) > near_mm
        keep = np.concatenate([keep_cones, keep_ells])
        look = self.look.astype(np.float64)
        look[0:3] = point(look[0:3].T).T  # rows as in `_LOOK_ROWS`
        for start in (3, 6, 9):  # axis, u, v
            look[start : start + 3] = (look[start : start + 3].T @ rotation).T
        look[21:30] = (look[21:30].T.reshape(-1, 3, 3) @ rotation).reshape(-1, 9).T
        texture = rotation if self.texture_rotation is None else self.texture_rotation @ rotation
        return _Geometry(
            n_cones=int(keep_cones.sum()),
            cone_p0=p0[keep_cones],
            cone_p1=p1[keep_cones],
            cone_axis=(self.cone_axis @ rotation)[keep_cones],
            cone_r0=self.cone_r0[keep_cones],
            cone_r1=self.cone_r1[keep_cones],
            cone_slope=self.cone_slope[keep_cones],
            cone_n0=(self.cone_n0 @ rotation)[keep_cones],
            cone_n1=(self.cone_n1 @ rotation)[keep_cones],
            cone_rim=rim[keep_cones],
            ell_centre=point(self.ell_centre)[keep_ells],
            ell_q=(self.ell_q @ rotation)[keep_ells],
            cap_a=cap_a[keep_ells],
            cap_b=cap_b[keep_ells],
            cap_r=self.cap_r[keep_ells],
            obj=self.obj[keep],
            shade_class=self.shade_class[keep],
            seed=self.seed[keep],
            look=look[:, keep].astype(np.float32),
            texture_rotation=texture,
        )


_LOOK_ROWS: dict[str, slice | int] = {
    "origin": slice(0, 3),
    "axis": slice(3, 6),
    "u": slice(6, 9),
    "v": slice(9, 12),
    "s0": 12,
    "r_ref": 13,
    "tex": slice(14, 17),
    "rgb": slice(17, 20),
    "slope": 20,
    "q": slice(21, 30),
}


class _SceneBuilder:
    """Collects primitives (cone segments and ellipsoids) with their looks."""

    _SURFACE = ("obj", "material", "rgb", "seed", "origin", "axis", "u", "s0", "r_ref", "tex")

    def __init__(self) -> None:
        self.semantic: list[int] = []
        self._cones: dict[str, list[np.ndarray]] = {k: [] for k in ("p0", "p1", "r0", "r1", "n0", "n1", *self._SURFACE)}
        self._ellipsoids: dict[str, list[np.ndarray]] = {k: [] for k in ("centre", "rot", "axes", *self._SURFACE)}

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
            self._cones,
            len(seg),
            p0=points[:-1],
            p1=points[1:],
            r0=radii[:-1],
            r1=radii[1:],
            n0=joint_n[:-1],
            n1=joint_n[1:],
            origin=points[:-1],
            axis=axis,
            u=frames[:, :, 1],
            s0=s_cum[:-1],
            **look,
        )
        ends = frames[[0, -1]]
        self._append(
            self._ellipsoids,
            2,
            centre=points[[0, -1]],
            rot=ends,
            axes=np.repeat(radii[[0, -1], None], 3, axis=1),
            origin=points[[0, -1]],
            axis=ends[:, :, 0],
            u=ends[:, :, 1],
            s0=s_cum[[0, -1]],
            **look,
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
            self._ellipsoids,
            len(centres),
            centre=centres,
            rot=rots,
            axes=axes,
            obj=obj,
            material=_SOLID,
            rgb=rgb,
            seed=seed,
            origin=centres,
            axis=rots[:, :, 0],
            u=rots[:, :, 1],
            s0=0.0,
            r_ref=1.0,
            tex=tex,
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
        ring = np.cos(phi)[None, :, None] * basis[:, None, :, 1] + np.sin(phi)[None, :, None] * basis[:, None, :, 2]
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
            "origin": look["origin"],
            "axis": look["axis"],
            "u": look["u"],
            "v": np.cross(look["axis"], look["u"]),
            "s0": look["s0"],
            "r_ref": look["r_ref"],
            "tex": look["tex"],
            "rgb": look["rgb"],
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


def _pick_joint(rng: np.random.Generator, points: np.ndarray, cam: _Camera, span: tuple[float, float]) -> int:
    """A random in-frame joint (not the last), preferably within ``span`` of the axis."""
    idx = np.arange(len(points) - 1)
    u, v = cam.project(points[:-1])
    margin = 60.0
    ok = (u >= margin) & (u < cam.width - margin) & (v >= margin) & (v < cam.height - margin)
    pref = ok & (idx >= span[0] * len(idx)) & (idx <= span[1] * len(idx))
    pool = idx[pref] if pref.any() else idx[ok] if ok.any() else idx
    return int(rng.choice(pool))


_Tube = tuple[np.ndarray, np.ndarray, bool]


def _trunk_axis(rng: np.random.Generator, cam: _Camera, side: float) -> tuple[np.ndarray, np.ndarray]:
    """A near-vertical trunk 130-150 px wide at 1.75-2 m, on the far side from ``side``."""
    z = rng.uniform(1750.0, 2000.0)
    u = rng.uniform(0.14, 0.26) * cam.width
    u = u if side > 0 else cam.width - u
    lean = rng.uniform(-40.0, 40.0)
    top = cam.backproject(u + lean, -150.0, z - rng.uniform(0.0, 80.0))
    bottom = cam.backproject(u - lean, cam.height + 150.0, z)
    return _tube_axis(
        top,
        (top + bottom) / 2,
        bottom,
        cam,
        taper=(0.92, 1.08),
        width_px=rng.uniform(130.0, 150.0),
        fit="mean",
    )


def _thick_branches(
    rng: np.random.Generator,
    cam: _Camera,
    trunk: tuple[np.ndarray, np.ndarray],
    side: float,
    n: int,
    diameters_mm: np.ndarray | None = None,
) -> list[_Tube]:
    """Thick branches from the trunk axis towards ``side``, 50-95 px wide on average
    (or of mean diameter ``diameters_mm``, one per branch).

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
            base,
            (base + tip) / 2 + sag,
            tip,
            cam,
            taper=(1.3, 0.7),
            width_px=rng.uniform(50.0, 95.0),
            fit="mean",
        )
        if diameters_mm is not None:
            radii = radii * (0.5 * diameters_mm[i] / radii.mean())
        tubes.append((pts, radii * min(1.0, base_cap / radii[0]), False))
    return tubes


def _thin_branches(
    rng: np.random.Generator, cam: _Camera, parents: list[np.ndarray], n: int, diameters_mm: np.ndarray | None = None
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
        ub, vb = (float(c) for c in cam.project(base))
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
            base,
            (base + tip) / 2 + sag,
            tip,
            cam,
            taper=(1.2, 0.8),
            width_px=rng.uniform(14.0, 22.0),
            fit="max",
        )
        if diameters_mm is not None:
            radii = radii * (0.5 * diameters_mm[j] / radii.mean())
        tubes.append((pts, radii, True))
    return tubes


def _add_foliage(
    b: _SceneBuilder,
    rng: np.random.Generator,
    cam: _Camera,
    tubes: list[_Tube],
    n: int,
    *,
    covering: bool = False,
    needles: tuple[int, int] = (150, 260),
) -> list[tuple[int, int]]:
    """Needle clumps touching target branches; returns (clump object, branch id) pairs.

    Each clump is a dark green core ellipsoid (45-75 mm) whose surface
    reaches into the host branch near its outer end, beside or behind it so
    it touches without hiding it (``covering``: on any side, in front
    included, so its needles cover part of the branch), and ``needles``
    needles (thin ellipsoids, 90-150 mm long) radiating from it.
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
        offset = -offset if offset[2] < -0.3 and not covering else offset
        core_r = rng.uniform(45.0, 75.0)
        centre = pts[k] + offset * (radii[k] + 0.6 * core_r)
        obj = b.new_object(_FOLIAGE)
        touching.append((obj, host))
        core_axes = core_r * np.array([[1.0, rng.uniform(0.65, 0.9), rng.uniform(0.65, 0.9)]])
        b.add_ellipsoids(
            obj,
            centre[None],
            _random_rotations(rng, 1),
            core_axes,
            rgb=(58.0, 88.0, 42.0),
            seed=_seed(rng),
            tex=(9.0, 9.0, 0.45),
        )
        _add_needles(
            b,
            rng,
            obj,
            centre,
            core_r,
            count=needles,
            start=(0.2, 0.9),
            spread=0.35,
            half_mm=(45.0, 75.0),
            rgb=([55.0, 100.0, 35.0], [90.0, 140.0, 60.0]),
        )
    return touching


def _add_stem(
    b: _SceneBuilder,
    rng: np.random.Generator,
    cam: _Camera,
    obj: int,
    u: float,
    z: float,
    *,
    reach_px: float,
    lean_px: float,
    width_mm: tuple[float, float],
    taper: tuple[float, float],
    rgb: tuple[float, float, float],
    tex: tuple[float, float, float],
) -> None:
    """A near-vertical stem at image column ``u`` and depth ``z`` through the whole frame (``reach_px`` beyond it),
    leaning up to ``lean_px``, its diameter drawn from ``width_mm``."""
    top = cam.backproject(u, -reach_px, z)
    bottom = cam.backproject(u + rng.uniform(-lean_px, lean_px), cam.height + reach_px, z)
    pts, radii = _tube_axis(
        top,
        (top + bottom) / 2,
        bottom,
        cam,
        taper=taper,
        width_px=rng.uniform(*width_mm) * _FULL_FOCAL_PX / z,
        fit="mean",
    )
    b.add_tube(obj, pts, radii, rgb=_tint(rng, rgb), seed=_seed(rng), tex=tex)


def _add_needles(
    b: _SceneBuilder,
    rng: np.random.Generator,
    obj: int,
    centre: np.ndarray,
    core_r: float,
    *,
    count: tuple[int, int],
    start: tuple[float, float],
    spread: float,
    half_mm: tuple[float, float],
    rgb: tuple[list[float], list[float]],
) -> None:
    """Needles (thin ellipsoids 1.5-2.5 mm thick) radiating from a clump's core: each starts at ``start`` times the
    core's radius along a random direction and points along it, ``spread`` off."""
    m = int(rng.integers(*count))
    dirs = _unit(rng.normal(size=(m, 3)))
    starts = centre + dirs * core_r * rng.uniform(*start, (m, 1))
    needle = _unit(dirs + spread * rng.normal(size=(m, 3)))
    half = rng.uniform(*half_mm, m)
    thick = rng.uniform(1.5, 2.5, m)
    colours = rng.uniform(rgb[0], rgb[1], (m, 3))
    b.add_ellipsoids(
        obj,
        starts + 0.9 * half[:, None] * needle,
        _frames(needle, _perpendicular(needle)),
        np.stack([half, thick, thick], 1),
        rgb=colours,
        seed=_seed(rng),
        tex=(6.0, 6.0, 0.15),
    )


def _add_far_trees(b: _SceneBuilder, rng: np.random.Generator, cam: _Camera, n: int) -> None:
    """Dark trees 4-10 m away: a vertical trunk and a crown of 9-13 blobs."""
    for _ in range(n):
        z = rng.uniform(4000.0, 10000.0)
        u = rng.uniform(0.04, 0.96) * cam.width
        obj = b.new_object(_FAR_TREE)
        _add_stem(
            b,
            rng,
            cam,
            obj,
            u,
            z,
            reach_px=100.0,
            lean_px=30.0,
            width_mm=(220.0, 400.0),
            taper=(0.9, 1.1),
            rgb=(70.0, 62.0, 56.0),
            tex=(60.0, 15.0, 0.4),
        )
        # The crown spans 140-280 px in the full-scale image.
        crown_r = rng.uniform(70.0, 140.0) * z / _FULL_FOCAL_PX
        crown_v = rng.uniform(0.05, 0.45) * cam.height
        crown = cam.backproject(u + rng.uniform(-80.0, 80.0), crown_v, z)
        m = int(rng.integers(9, 14))
        ball = _unit(rng.normal(size=(m, 3))) * rng.uniform(0.0, 0.6, (m, 1)) ** (1 / 3)
        b.add_ellipsoids(
            obj,
            crown + crown_r * ball,
            _random_rotations(rng, m),
            crown_r * rng.uniform(0.3, 0.5, (m, 3)),
            rgb=_tint(rng, (34.0, 52.0, 40.0)),
            seed=_seed(rng),
            tex=(60.0, 60.0, 0.45),
        )


def _add_stems(b: _SceneBuilder, rng: np.random.Generator, cam: _Camera, n: int) -> None:
    """Other trees' stems 2.6-4.5 m away, 150-300 mm across, bark like the trunk's: background a branch is seen
    against, as in a plantation's rows (their class is ``far_tree``, the background)."""
    for _ in range(n):
        z = rng.uniform(2600.0, 4500.0)
        u = rng.uniform(0.05, 0.95) * cam.width
        obj = b.new_object(_FAR_TREE)
        _add_stem(
            b,
            rng,
            cam,
            obj,
            u,
            z,
            reach_px=120.0,
            lean_px=60.0,
            width_mm=(150.0, 300.0),
            taper=(0.95, 1.05),
            rgb=(104.0, 96.0, 88.0),
            tex=(40.0, 8.0, 0.5),
        )


def _add_backdrop(b: _SceneBuilder, rng: np.random.Generator, cam: _Camera, n: int) -> None:
    """Needle masses of the neighbouring trees 2.4-4 m away, behind the branches, touching none."""
    for _ in range(n):
        z = rng.uniform(2400.0, 4000.0)
        centre = cam.backproject(rng.uniform(0.0, 1.0) * cam.width, rng.uniform(0.0, 1.0) * cam.height, z)
        obj = b.new_object(_FOLIAGE)
        core_r = rng.uniform(120.0, 260.0)
        axes = core_r * np.array([[1.0, rng.uniform(0.6, 0.9), rng.uniform(0.6, 0.9)]])
        b.add_ellipsoids(obj, centre[None], _random_rotations(rng, 1), axes, rgb=(50.0, 78.0, 38.0), seed=_seed(rng), tex=(12.0, 12.0, 0.5))
        _add_needles(
            b,
            rng,
            obj,
            centre,
            core_r,
            count=(300, 450),
            start=(0.4, 0.95),
            spread=0.4,
            half_mm=(50.0, 80.0),
            rgb=([50.0, 90.0, 32.0], [85.0, 130.0, 55.0]),
        )


#: Full-scale image width below which a branch is thin: V2's erosion by r_e = 15 px deletes it.
_THIN_WIDTH_PX = 30.0


def _pruner_diameters(rng: np.random.Generator, n_thick: int, n_thin: int) -> tuple[np.ndarray, np.ndarray]:
    """Branch diameters (mm) of a pruning job: branches from the trunk mostly 20-50 mm (log-uniform), one in
    five 55-90 mm; twigs from them 10-18 mm."""
    thick = np.where(rng.random(n_thick) < 0.2, rng.uniform(55.0, 90.0, n_thick), np.exp(rng.uniform(np.log(20.0), np.log(50.0), n_thick)))
    thin = np.exp(rng.uniform(np.log(10.0), np.log(18.0), n_thin))
    return thick, thin


def _pruner_layout(rng: np.random.Generator, *, n_thick: int, n_thin: int, n_foliage: int, n_far_trees: int) -> _Layout:
    """A pruner's view: the classic layout's trunk and crossing branches with diameters from the pruning range
    (:func:`_pruner_diameters`), needle clumps that may cover them, other trees' stems and needle masses
    behind them, and "thin" meaning what V2's erosion deletes (under 30 px at full scale)."""
    cam = _camera(1.0)
    side = 1.0 if rng.random() < 0.5 else -1.0
    trunk = _trunk_axis(rng, cam, side)
    thick_d, thin_d = _pruner_diameters(rng, n_thick, n_thin)
    tubes = _thick_branches(rng, cam, trunk, side, n_thick, thick_d)
    parents = [pts for pts, _, _ in tubes] or [trunk[0]]
    tubes += _thin_branches(rng, cam, parents, n_thin, thin_d)
    tubes = [(pts, radii, bool(_image_widths(pts, radii, cam)[0].max() < _THIN_WIDTH_PX)) for pts, radii, _ in tubes]
    b = _SceneBuilder()
    for pts, radii, _ in tubes:
        b.add_tube(b.new_object(_BRANCH), pts, radii, rgb=_tint(rng, (122.0, 104.0, 88.0)), seed=_seed(rng), tex=(16.0, 4.5, 0.3))
    b.add_tube(b.new_object(_TRUNK), *trunk, rgb=_tint(rng, (112.0, 104.0, 96.0)), seed=_seed(rng), tex=(40.0, 8.0, 0.5))
    touching = _add_foliage(b, rng, cam, tubes, n_foliage, covering=True, needles=(260, 420))
    _add_stems(b, rng, cam, 3)
    _add_backdrop(b, rng, cam, 6)
    _add_far_trees(b, rng, cam, n_far_trees)
    return _Layout(b.build(), np.asarray(b.semantic, dtype=np.uint8), tubes, touching)


def _layout(rng: np.random.Generator, *, n_thick: int, n_thin: int, n_foliage: int, n_far_trees: int) -> _Layout:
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
            b.new_object(_BRANCH),
            pts,
            radii,
            rgb=_tint(rng, (122.0, 104.0, 88.0)),
            seed=_seed(rng),
            tex=(16.0, 4.5, 0.42),
        )
    b.add_tube(
        b.new_object(_TRUNK),
        *trunk,
        rgb=_tint(rng, (112.0, 104.0, 96.0)),
        seed=_seed(rng),
        tex=(40.0, 8.0, 0.5),
    )
    touching = _add_foliage(b, rng, cam, tubes, n_foliage)
    _add_far_trees(b, rng, cam, n_far_trees)
    return _Layout(b.build(), np.asarray(b.semantic, dtype=np.uint8), tubes, touching)
