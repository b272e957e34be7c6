"""Ray casting of both views with exact ray-quadric intersections, supersampled [Pha16]_.

References
----------
.. [Pha16] M. Pharr, W. Jakob and G. Humphreys, *Physically Based Rendering*,
   3rd ed., Morgan Kaufmann, 2016: section 3.2 (ray-sphere, mapped here to
   ellipsoids by an affine change of frame), section 3.5 (ray-cone) and
   section 7 (supersampling as box-filtered anti-aliasing).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass

import cv2
import numpy as np

from stages.samples._camera import _Camera
from stages.samples._layout import (
    _CAP_BARK,
    _CONE_BARK,
    _LOOK_ROWS,
    _SOLID_ELLIPSOID,
    _Geometry,
)
from stages.samples._textures import _albedo

__all__ = []


@dataclass(frozen=True)
class Lighting:
    """A directional light (unit vector towards it, camera frame: X right, Y down, Z ahead) and how much
    of the colour is ambient (sky light) and how much diffuse (the light itself). Surfaces facing away
    from the light get the ambient term only, and so do those another surface hides from it where the
    renderer is given a :class:`_ShadowMap`."""

    towards: np.ndarray
    ambient: float
    diffuse: float


def _towards(x: float, y: float, z: float) -> np.ndarray:
    return (np.array([x, y, z]) / np.linalg.norm([x, y, z])).astype(np.float32)


LIGHTING = {
    # sun above, left and behind the camera; the ambient term keeps shadowed bark dark grey, as sky light does
    "sun": Lighting(_towards(-0.35, -0.8, -0.5), 0.38, 0.72),
    # an overcast sky: light from everywhere above, little contrast between the lit and the turned-away side
    "overcast": Lighting(_towards(0.0, -1.0, -0.2), 0.78, 0.28),
    # a low sun from the side: a hard terminator along every branch, the far side nearly black
    "low_sun": Lighting(_towards(-0.95, -0.15, -0.27), 0.16, 1.0),
    # the sun behind the branches, facing the camera: the surfaces the camera sees are in shade
    "backlit": Lighting(_towards(0.25, -0.45, 0.86), 0.3, 0.85),
}


# Overlap of neighbouring cone segments past their shared mitre plane, as a
# fraction of the radius (see `_cone_table`).
_MITRE_OVERLAP = 0.02


# Sub-sample rays per row band (bounds the band's buffers) and candidate
# (ray, primitive) pairs per intersection batch (sized so the batch's
# temporaries stay in cache).
_BAND_RAYS = 1 << 20


_BATCH_PAIRS = 1 << 16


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
            (au + 0.5) * s - 0.5,
            (av + 0.5) * s - 0.5,
            e[0],
            e[1],
            lo_l * s - margin,
            hi_l * s + margin,
            lo_m * s - margin,
            hi_m * s + margin,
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
        corner_y = [ay + l * ey + m * ex for l in (l0, l1) for m in (m0, m1)]  # noqa: E741 - l, m: the paper's edge parameters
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
    lighting: Lighting,
    cls: int,
    origin_x: float,
    prim: np.ndarray,
    t: np.ndarray,
    dx: np.ndarray,
    dy: np.ndarray,
    shadow: _ShadowMap | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Lambertian colour (n, 3) of hits on primitives of one shading class, and whether each is in a cast shadow.

    ``albedo (ambient + diffuse max(0, n . L) lit)``, ``lit`` 0 where
    ``shadow`` says another surface hides the point from the light. The cone normal tilts
    against the taper, ``n ~ r_hat - k a``; the ellipsoid normal is the
    gradient ``q^T q (X - c)``. Works in batches of `_BATCH_PAIRS` hits so
    the float32 temporaries stay in cache.
    """
    out = np.empty((len(prim), 3), np.float32)
    shadowed = np.zeros(len(prim), bool)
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
        towards = lighting.towards
        cos = (towards[0] * normal[0] + towards[1] * normal[1] + towards[2] * normal[2]) / np.sqrt(
            normal[0] ** 2 + normal[1] ** 2 + normal[2] ** 2
        )
        lit = np.maximum(cos, 0.0)
        if shadow is not None:
            point = [(origin_x + tp * dx[part]).astype(np.float32), (tp * dy[part]).astype(np.float32), tp.astype(np.float32)]
            hidden = shadow.lit(point, cos)
            shadowed[part] = (hidden < 0.5) & (cos > 0.0)
            lit = lit * hidden
        light = lighting.ambient + lighting.diffuse * lit
        seed = _expand_runs(g.seed[None], p)[0]
        if cls == _SOLID_ELLIPSOID and g.texture_rotation is not None:
            r = g.texture_rotation.astype(np.float32)
            w = [r[i, 0] * w[0] + r[i, 1] * w[1] + r[i, 2] * w[2] for i in range(3)]
        out[part] = (_albedo(look, seed, w, bark=cls != _SOLID_ELLIPSOID) * light).T
    return out, shadowed


# The light's camera stands this far from the scene: the sun's rays across a few metres are parallel to
# within a few milliradians.
_LIGHT_DISTANCE_MM = 50_000.0


@dataclass(frozen=True)
class _ShadowMap:
    """The depth of the nearest surface along the light, seen from a camera far towards it ([Wil78]_).

    A point X (the scene's frame) is in shadow when its depth from the
    light's camera exceeds the map's at its projection by more than the
    bias: a texel plus the surface's slope to the light across it (a
    surface at a grazing angle to the light spans depths within one texel).

    .. [Wil78] L. Williams, "Casting curved shadows on curved surfaces",
       SIGGRAPH 1978.
    """

    rotation: np.ndarray
    centre: np.ndarray
    cam: _Camera
    depth: np.ndarray
    texel_mm: float

    def lit(self, x: list[np.ndarray], cos: np.ndarray) -> np.ndarray:
        """1 where the points ``x`` (three float32 arrays) see the light, 0 where a surface hides them."""
        r, c = self.rotation.astype(np.float32), self.centre.astype(np.float32)
        rel = [x[i] - c[i] for i in range(3)]
        local = [rel[0] * r[0, j] + rel[1] * r[1, j] + rel[2] * r[2, j] for j in range(3)]
        u = np.rint(self.cam.fx * local[0] / local[2] + self.cam.cx).astype(np.int64)
        v = np.rint(self.cam.fy * local[1] / local[2] + self.cam.cy).astype(np.int64)
        inside = (u >= 0) & (u < self.cam.width) & (v >= 0) & (v < self.cam.height)
        nearest = np.full(u.shape, np.inf, np.float32)
        nearest[inside] = self.depth[v[inside], u[inside]]
        slope = np.sqrt(np.maximum(1.0 - cos * cos, 0.0)) / np.maximum(cos, 0.05)
        bias = self.texel_mm * (1.5 + np.minimum(slope, 4.0))
        return (local[2] <= nearest + bias).astype(np.float32)


def _shadow_map(g: _Geometry, lighting: Lighting, bounds: np.ndarray, texel_mm: float = 2.0, max_side: int = 3000) -> _ShadowMap:
    """The shadow map of ``g`` under ``lighting`` over the region spanned by the points ``bounds`` (n, 3).

    Texels are ``texel_mm`` at the region (coarser where the region would
    need more than ``max_side`` texels a side); what lies outside the region
    is taken as lit.
    """
    towards = lighting.towards.astype(np.float64)
    forward = -towards / np.linalg.norm(towards)
    up = np.array([0.0, 1.0, 0.0]) if abs(forward[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    right = np.cross(up, forward)
    right /= np.linalg.norm(right)
    rotation = np.column_stack([right, np.cross(forward, right), forward])
    middle = 0.5 * (bounds.min(axis=0) + bounds.max(axis=0))
    centre = middle - forward * _LIGHT_DISTANCE_MM
    local = (bounds - centre) @ rotation
    plane = local[:, :2] / local[:, 2:3]  # the bounds on the light camera's plane at unit depth
    low, high = plane.min(axis=0), plane.max(axis=0)
    focal = min(_LIGHT_DISTANCE_MM / texel_mm, (max_side - 2) / max(float((high - low).max()), 1e-9))
    width, height = (int(np.ceil((high - low)[i] * focal)) + 2 for i in range(2))
    cam = _Camera(width, height, focal, focal, -low[0] * focal + 1.0, -low[1] * focal + 1.0)
    moved = g.moved(rotation, centre, near_mm=1.0)
    xt = (np.arange(width) - cam.cx) / cam.fx
    yt = (np.arange(height) - cam.cy) / cam.fy
    rect = _rectangles(moved, cam, 0.0, 1)
    nc = moved.n_cones
    origin = np.zeros(3)
    kinds = [
        (_hit_cones, _cone_table(moved, origin), rect[:, :nc], 0),
        (_hit_ellipsoids, _ellipsoid_table(moved, origin), rect[:, nc:], nc),
    ]
    depth = np.empty((height, width), np.float32)
    band = max(1, _BAND_RAYS // width)
    for r0 in range(0, height, band):
        r1 = min(height, r0 + band)
        zbuf, _ = _cast_band(kinds, (r0, r1), xt, yt)
        depth[r0:r1] = zbuf.reshape(r1 - r0, width)
    return _ShadowMap(rotation, centre, cam, depth, _LIGHT_DISTANCE_MM / focal)


@dataclass(frozen=True)
class _View:
    colour: np.ndarray
    depth: np.ndarray
    obj: np.ndarray
    labels: np.ndarray | None
    shadow: np.ndarray | None = None  # the central sub-sample's surface faces the light but lies in a cast shadow


def _render_view(
    g: _Geometry,
    cam: _Camera,
    origin_x: float,
    s: int,
    sky: np.ndarray,
    n_targets: int,
    lighting: Lighting = LIGHTING["sun"],
    shadow: _ShadowMap | None = None,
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
    shadows = np.zeros((height, width), bool) if shadow is not None else None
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
        dark = np.zeros(zid.shape, bool)
        for kind in (_CONE_BARK, _CAP_BARK, _SOLID_ELLIPSOID):
            mine = hit[cls == kind]
            sub[mine], dark[mine] = _shade(
                g, lighting, kind, origin_x, zid[mine], zbuf[mine], xt[mine % ws], yt[r0 * s + mine // ws], shadow
            )
        # INTER_AREA at an integer factor is the exact s x s block mean.
        colour[r0:r1] = cv2.resize(sub.reshape(h * s, ws, 3), (width, h), interpolation=cv2.INTER_AREA)
        zbuf, zid = zbuf.reshape(h * s, ws), zid.reshape(h * s, ws)
        obj_sub = np.where(zid >= 0, g.obj[zid], -1)
        depth[r0:r1] = zbuf[mid::s, mid::s]
        if shadows is not None:
            shadows[r0:r1] = dark.reshape(h * s, ws)[mid::s, mid::s]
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
    return _View(colour, depth, obj, labels, shadows)
