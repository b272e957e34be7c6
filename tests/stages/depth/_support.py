"""What the depth filters' tests share: small scenes, reference implementations, the filters by name."""

from __future__ import annotations

import math

import numba
import numpy as np
import pytest

from stages.depth._bilateral import adaptive_bilateral, branch_sigma_d
from stages.depth._global import iqr_outliers, mad_global, zscore_outliers
from stages.depth._guided import guided_filter
from stages.depth._local import local_mad, local_outliers, median_smooth, spatial_consensus


def _scene(seed: int = 0, shape: tuple[int, int] = (40, 60)) -> tuple[np.ndarray, np.ndarray]:
    """Noisy sloped plane with spikes, NaN holes and a ragged branch mask.

    Outside the mask the crop holds junk (NaN, inf, huge values) that no
    function may read.
    """
    rng = np.random.default_rng(seed)
    h, w = shape
    yy, xx = np.mgrid[:h, :w]
    depth = 1000 + 0.5 * xx + 0.3 * yy + rng.normal(0, 3, shape)
    spikes = rng.random(shape) < 0.03
    depth[spikes] += rng.choice([-1, 1], spikes.sum()) * rng.uniform(50, 300, spikes.sum())
    depth = depth.astype(np.float32)
    mask = np.abs(yy - h / 2 - 5 * np.sin(xx / 9)) < h / 3
    mask &= rng.random(shape) > 0.05
    depth[mask & (rng.random(shape) < 0.08)] = np.nan
    ys, xs = np.nonzero(mask)
    depth[ys[7], xs[7]] = np.inf  # non-finite in the mask: invalid, like NaN
    junk = np.array([np.nan, np.inf, -np.inf, 1e30, -5.0, 0.0], dtype=np.float32)
    depth[~mask] = rng.choice(junk, (~mask).sum())
    return depth, mask


def _guidance(shape: tuple[int, int], seed: int = 5) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.random(shape).astype(np.float32)


def _plane(shape: tuple[int, int], seed: int, noise: float) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return (1000 + rng.normal(0, noise, shape)).astype(np.float32)


def _window_values(depth: np.ndarray, mask: np.ndarray, y: int, x: int, window: int) -> np.ndarray:
    """Valid in-mask values of the window centred on (y, x), by brute force."""
    r = window // 2
    y0, x0 = max(0, y - r), max(0, x - r)
    values = depth[y0 : y + r + 1, x0 : x + r + 1]
    keep = mask[y0 : y + r + 1, x0 : x + r + 1] & np.isfinite(values)
    return values[keep]


def _bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float32).view(np.uint32)


def _with_threads(count: int, func, *args, **kwargs):
    """Call ``func`` with numba limited to ``count`` threads."""
    before = numba.get_num_threads()
    numba.set_num_threads(count)
    try:
        return func(*args, **kwargs)
    finally:
        numba.set_num_threads(before)


needs_two_threads = pytest.mark.skipif(numba.config.NUMBA_NUM_THREADS < 2, reason="numba has a single thread here")


DEPTH_FUNCTIONS = {
    "iqr_outliers": iqr_outliers,
    "zscore_outliers": zscore_outliers,
    "local_outliers": local_outliers,
    "median_smooth": median_smooth,
    "mad_global": mad_global,
    "spatial_consensus": spatial_consensus,
    "spatial_consensus_neighbours": lambda d, m: spatial_consensus(d, m, consensus="neighbours"),
    "local_mad": local_mad,
    "guided_filter": lambda d, m: guided_filter(d, m, _guidance(d.shape)),
    "adaptive_bilateral": adaptive_bilateral,
    "adaptive_bilateral_square": lambda d, m: adaptive_bilateral(d, m, footprint="square"),
}


all_functions = pytest.mark.parametrize("func", DEPTH_FUNCTIONS.values(), ids=DEPTH_FUNCTIONS.keys())


def _row(values: list[float]) -> tuple[np.ndarray, np.ndarray]:
    """One branch row of the given values, plus an out-of-mask junk row."""
    depth = np.array([values, [np.nan] * len(values)], dtype=np.float32)
    depth[1, 0] = 1e6
    mask = np.zeros(depth.shape, dtype=bool)
    mask[0] = True
    return depth, mask


def _ramp(shape: tuple[int, int] = (21, 25)) -> np.ndarray:
    yy, xx = np.mgrid[: shape[0], : shape[1]]
    return (1000 + 1.0 * xx + 0.37 * yy).astype(np.float32)


def _two_planes(seed: int) -> tuple[np.ndarray, np.ndarray]:
    depth = _plane((30, 40), seed, noise=2.0)
    depth[:, 20:] += 500
    return depth, np.ones(depth.shape, dtype=bool)


def _flying_cluster() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A noisy plane at 1 m with a 5x5 patch of flying pixels 300 mm behind it."""
    depth = _plane((40, 60), seed=1, noise=2.0)
    cluster = np.zeros(depth.shape, dtype=bool)
    cluster[18:23, 28:33] = True
    depth[cluster] += 300.0
    return depth, np.ones(depth.shape, dtype=bool), cluster


READINGS = ["density", "window", "neighbours"]


def _box(y: int, x: int, radius: int) -> tuple[slice, slice]:
    return slice(max(0, y - radius), y + radius + 1), slice(max(0, x - radius), x + radius + 1)


def _guided_reference(depth, mask, guidance, radius, eps):
    """Masked He et al. guided filter, window by window."""
    valid = mask & np.isfinite(depth)
    h, w = depth.shape
    a = np.zeros((h, w))
    b = np.zeros((h, w))
    for y, x in zip(*np.nonzero(valid)):
        box = _box(y, x, radius)
        keep = valid[box]
        i, p = guidance[box][keep].astype(np.float64), depth[box][keep].astype(np.float64)
        a[y, x] = (np.mean(i * p) - i.mean() * p.mean()) / (i.var() + eps)
        b[y, x] = p.mean() - a[y, x] * i.mean()
    out = depth.astype(np.float64)
    for y, x in zip(*np.nonzero(valid)):
        box = _box(y, x, radius)
        keep = valid[box]
        out[y, x] = a[box][keep].mean() * guidance[y, x] + b[box][keep].mean()
    return out


def _bilateral_reference(depth, mask, sigma_d, sigma_s, radius, disc):
    valid = mask & np.isfinite(depth)
    out = depth.astype(np.float64)
    for y, x in zip(*np.nonzero(valid)):
        num = den = 0.0
        for v in range(y - radius, y + radius + 1):
            for u in range(x - radius, x + radius + 1):
                inside = 0 <= v < depth.shape[0] and 0 <= u < depth.shape[1]
                distance2 = (v - y) ** 2 + (u - x) ** 2
                if not inside or not valid[v, u] or (disc and distance2 > radius**2):
                    continue
                spatial = math.exp(-distance2 / (2 * sigma_s**2))
                rng = math.exp(-((float(depth[v, u]) - float(depth[y, x])) ** 2) / (2 * sigma_d**2))
                num += spatial * rng * float(depth[v, u])
                den += spatial * rng
        out[y, x] = num / den
    return out


_DEPTH, _MASK = _scene(shape=(8, 9))


_GUIDE = _guidance((8, 9))


BAD_PARAMETERS = [
    (iqr_outliers, {"alpha": 0.0}, "alpha"),
    (iqr_outliers, {"max_rounds": 0}, "max_rounds"),
    (iqr_outliers, {"max_rounds": 2.0}, "max_rounds"),
    (zscore_outliers, {"threshold": -1.0}, "threshold"),
    (local_outliers, {"window": 4}, "window"),
    (local_outliers, {"window": 0}, "window"),
    (local_outliers, {"beta": 0}, "beta"),
    (median_smooth, {"window": 6}, "window"),
    (median_smooth, {"window": True}, "window"),
    (median_smooth, {"window": 5.0}, "window"),
    (mad_global, {"tau_mad": 0.0}, "tau_mad"),
    (mad_global, {"tau_mad": math.inf}, "tau_mad"),
    (mad_global, {"max_rounds": -1}, "max_rounds"),
    (spatial_consensus, {"window": 10}, "window"),
    (spatial_consensus, {"gamma": -2.0}, "gamma"),
    (spatial_consensus, {"min_consensus": 1.5}, "min_consensus"),
    (spatial_consensus, {"min_consensus": -0.1}, "min_consensus"),
    (local_mad, {"window": -7}, "window"),
    (local_mad, {"tau_l": 0.0}, "tau_l"),
    (local_mad, {"tau_l": math.nan}, "tau_l"),
    (adaptive_bilateral, {"alpha_d": 0.0}, "alpha_d"),
    (adaptive_bilateral, {"sigma_s": 0.0}, "sigma_s"),
    (adaptive_bilateral, {"sigma_s": -7.0}, "sigma_s"),
    (adaptive_bilateral, {"radius": 0}, "radius"),
    (adaptive_bilateral, {"footprint": "circle"}, "footprint"),
    (branch_sigma_d, {"alpha_d": -1.0}, "alpha_d"),
]
