"""Procedural textures of the scene: bark and solid albedo from lattice value noise and its fractal
sums [Ebe03]_, and the sky.

References
----------
.. [Ebe03] D. S. Ebert, F. K. Musgrave, D. Peachey, K. Perlin and S. Worley,
   *Texturing and Modeling: A Procedural Approach*, 3rd ed., Morgan
   Kaufmann, 2003: lattice value noise and its fractal sums.
"""

from __future__ import annotations

import numpy as np

from stages.samples._camera import _FULL_FOCAL_PX, _FULL_HEIGHT, _Camera
from stages.samples._layout import _LOOK_ROWS

__all__ = []


# Odd multipliers that spread lattice coordinates over the 32-bit hash.
_HASH_MULTIPLIERS = (0x9E3779B1, 0x85EBCA77, 0xC2B2AE3D)


# Octaves of the bark texture: (frequency, weight); the finest also draws
# the dark fissures.
_BARK_OCTAVES = ((0.3, 0.2), (1.0, 0.5), (2.7, 0.3))


_SOLID_OCTAVES = ((1.0, 0.65), (2.7, 0.35))


def _value_noise(coords: list[np.ndarray], seed: np.ndarray, period: np.ndarray | None = None) -> np.ndarray:
    """Lattice value noise [Ebe03]_ in [0, 1) at points given per axis.

    Each integer lattice point gets a pseudo-random value, a 32-bit
    xorshift-multiply hash of the point and the uint32 ``seed``; values are
    blended with the smoothstep weight ``w = f^2 (3 - 2 f)`` of each
    fractional part ``f``, which makes the field C1. With ``period`` the last
    coordinate must lie in ``[0, period]`` and its lattice index wraps, so a
    coordinate running once around a tube closes up.
    """
    from stages.samples._kernels import value_noise  # lazy, for start-up: numba

    shape = np.broadcast_shapes(*(np.shape(x) for x in coords), np.shape(seed))
    points = np.empty((len(coords), int(np.prod(shape))), np.float64)
    for i, x in enumerate(coords):
        points[i] = np.broadcast_to(x, shape).reshape(-1)
    wrap = np.zeros(points.shape[1], np.int32) if period is None else np.broadcast_to(period, shape).reshape(-1).astype(np.int32)
    multipliers = np.array(_HASH_MULTIPLIERS[: len(coords)], np.uint32)
    out = np.empty(points.shape[1], np.float32)
    value_noise(points, multipliers, wrap, np.broadcast_to(seed, shape).reshape(-1).astype(np.uint32), out)
    return out.reshape(shape) * np.float32(2.0**-24)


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
        turns = np.arctan2(w[0] * v[0] + w[1] * v[1] + w[2] * v[2], w[0] * u[0] + w[1] * u[1] + w[2] * u[2]) * np.float32(1 / (2 * np.pi))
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


_SKY_COLOURS = {
    # (horizon colour, zenith colour, cloud colour), RGB: a blue sky; a grey overcast one; for a backlit
    # scene, the bright hazy sky around the sun
    "blue": ((158.0, 193.0, 236.0), (222.0, 233.0, 246.0), (248.0, 249.0, 251.0)),
    "overcast": ((196.0, 200.0, 206.0), (226.0, 228.0, 232.0), (238.0, 239.0, 241.0)),
    "bright": ((214.0, 228.0, 246.0), (246.0, 248.0, 252.0), (253.0, 253.0, 254.0)),
}


def _sky(cam: _Camera, colours: str = "blue") -> np.ndarray:
    """Sky colour (H, W, 3) float32 as a function of the ray direction only.

    Both cameras look the same way, so the sky is identical in the two views
    (zero disparity, as at infinity). A vertical gradient between two
    colours plus faint clouds from stretched value noise; smooth enough that
    one sample per pixel suffices. ``colours`` picks the palette of
    ``_SKY_COLOURS``.
    """
    low, high, cloud_colour = (np.array(c) for c in _SKY_COLOURS[colours])
    xt = ((np.arange(cam.width) - cam.cx) / cam.fx).astype(np.float32)
    yt = ((np.arange(cam.height) - cam.cy) / cam.fy).astype(np.float32)
    gx, gy = np.meshgrid(xt, yt)
    seed = np.full(gx.shape, 7, dtype=np.uint32)
    n = 0.65 * _value_noise([gx * 3.2, gy * 6.5], seed)
    n += 0.35 * _value_noise([gx * 9.9, gy * 20.0], seed + np.uint32(1))
    cloud = np.clip((n - 0.5) / 0.3, 0.0, 1.0)[..., None]
    g = np.clip(0.5 + gy * (_FULL_FOCAL_PX / _FULL_HEIGHT), 0.0, 1.0)[..., None]
    base = (1 - g) * low + g * high
    return (base + 0.45 * cloud * (cloud_colour - base)).astype(np.float32)
