"""The pieces of a branch's quality score: the disparity noise a frame shows, a branch's depth along its axis,
and one branch's estimate of its depth error."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stages.depth._statistics import _MAD_TO_SIGMA
from stages.geometry._geometry import principal_direction
from stages.types import QualityRecord

__all__ = ["PixelErrors", "axis_profile", "estimate_branch", "frame_gain", "pixel_errors", "robust_spread"]


def robust_spread(values: np.ndarray) -> float:
    """1.4826 · MAD: the standard deviation of a normal sample, unmoved by its outliers."""
    return float(_MAD_TO_SIGMA * np.median(np.abs(values - np.median(values))))


def axis_profile(rows: np.ndarray, cols: np.ndarray, z: np.ndarray, bin_px: float) -> np.ndarray:
    """The depth a branch's pixels would have if it varied only along the branch: the median depth of each
    ``bin_px``-long piece along the pixels' principal axis (pieces of 3 or more pixels), linearly
    interpolated between the pieces' centres and held beyond the last ones.

    A median per piece follows a curved or oblique branch and ignores a minority of wrong pixels in it;
    what it cannot follow is the branch's cross-section, whose depth changes by at most its radius.
    A piece is at least 1 px long: a shorter one holds no pixel more, and a frame-wide profile of
    sub-pixel pieces would be an array of empty ones (a length converted to a small frame can be that short).
    """
    bin_px = max(float(bin_px), 1.0)
    points = np.column_stack([cols, rows]).astype(np.float64)
    centred = points - points.mean(axis=0)
    if len(points) < 2 or not centred.any():
        return np.full(z.shape, float(np.median(z)))
    along = centred @ principal_direction(points)
    piece = np.floor((along - along.min()) / bin_px).astype(np.int64)
    order = np.lexsort((z, piece))
    counts = np.bincount(piece)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    kept = np.flatnonzero(counts >= 3)
    if kept.size == 0:
        return np.full(z.shape, float(np.median(z)))
    ordered = z[order].astype(np.float64)
    lower = ordered[starts[kept] + (counts[kept] - 1) // 2]
    upper = ordered[starts[kept] + counts[kept] // 2]
    centres = np.bincount(piece, weights=along)[kept] / counts[kept]
    return np.interp(along, centres, 0.5 * (lower + upper))


@dataclass(frozen=True)
class PixelErrors:
    """A branch's per-pixel error estimates of three kinds (NaN where a kind does not apply), before the gain."""

    photometric: np.ndarray
    neighbour: np.ndarray
    geometric: np.ndarray
    confirmed: np.ndarray

    @property
    def matched(self) -> np.ndarray:
        return np.isfinite(self.photometric)

    @property
    def near(self) -> np.ndarray:
        """Unmatched pixels with a sure match within reach."""
        return np.isfinite(self.neighbour)

    def gain(self, min_pixels: int, frame_gain: float) -> float:
        """The branch's :func:`_gain` on its matched pixels (``frame_gain`` with fewer than ``min_pixels``)."""
        matched = self.matched
        return frame_gain if matched.sum() < min_pixels else _gain(self.photometric[matched], self.geometric[matched])


def _nearest(rows: np.ndarray, cols: np.ndarray, known: np.ndarray, values: np.ndarray, reach: float) -> np.ndarray:
    """At each pixel (``rows``, ``cols``) not ``known``, the value of the nearest ``known`` one within ``reach``
    px (Euclidean), NaN beyond it and at the known pixels themselves."""
    from scipy.ndimage import distance_transform_edt  # lazy, for start-up: SciPy

    out = np.full(rows.shape, np.nan)
    if not known.any() or known.all():
        return out
    r0, c0 = rows.min(), cols.min()
    free = np.ones((rows.max() - r0 + 1, cols.max() - c0 + 1), bool)
    free[rows[known] - r0, cols[known] - c0] = False
    distance, (near_rows, near_cols) = distance_transform_edt(free, return_indices=True)
    lookup = np.full(free.shape, np.nan)
    lookup[rows[known] - r0, cols[known] - c0] = values[known]
    at = (rows - r0, cols - c0)
    within = ~known & (distance[at] <= reach)
    out[within] = lookup[near_rows[at], near_cols[at]][within]
    return out


def pixel_errors(
    z: np.ndarray,
    reference_z: np.ndarray,
    rows: np.ndarray,
    cols: np.ndarray,
    *,
    focal_baseline: float,
    noise_px: float,
    reference_noise_px: float,
    reach_px: float,
    bin_px: float,
    confirm_px: float,
) -> PixelErrors:
    """Per pixel of a branch, from its kept depths ``z`` (mm) at (``rows``, ``cols``) and the photometric
    reference's depth there (``reference_z``, NaN where it found no sure match), with σ(Z, s) = Z² s / (f B)
    the depth noise of a disparity noise s:

    - photometric, where matched: √((Z - Z_ref)² + σ(Z, s_ref)²);
    - neighbour, where unmatched with a sure match within ``reach_px``: √((Z - Z_near)² + σ(Z, s_d)²), Z_near
      the nearest sure match's depth;
    - geometric, everywhere: √((Z - Z_axis)² + σ(Z, s_d)²), Z_axis the branch's :func:`axis_profile`;
    - confirmed: matched, and the two disparities within ``confirm_px``.

    A pixel of another surface kept in the mask is compared, through its neighbours, with that surface's
    sure matches rather than the branch's profile: what it shows is measured, not whether it is the branch.
    """
    z = z.astype(np.float64)
    matched = np.isfinite(reference_z)
    scale = z**2 / focal_baseline
    photometric = np.sqrt((z - reference_z) ** 2 + (scale * reference_noise_px) ** 2)
    neighbour = np.sqrt((z - _nearest(rows, cols, matched, reference_z, reach_px)) ** 2 + (scale * noise_px) ** 2)
    geometric = np.sqrt((z - axis_profile(rows, cols, z, bin_px)) ** 2 + (scale * noise_px) ** 2)
    with np.errstate(invalid="ignore", divide="ignore"):
        confirmed = matched & (np.abs(focal_baseline / z - focal_baseline / reference_z) <= confirm_px)
    return PixelErrors(photometric, neighbour, geometric, confirmed)


def _gain(photometric: np.ndarray, geometric: np.ndarray) -> float:
    """Median photometric over median geometric error of the same matched pixels, at least 1 (1 without any)."""
    return max(float(np.median(photometric) / np.median(geometric)), 1.0) if photometric.size else 1.0


def frame_gain(branches: list[PixelErrors]) -> float:
    """The frame's gain: :func:`_gain` over the matched pixels of all its branches."""
    photometric = [b.photometric[b.matched] for b in branches]
    geometric = [b.geometric[b.matched] for b in branches]
    return _gain(np.concatenate(photometric), np.concatenate(geometric)) if branches else 1.0


def _mean(values: np.ndarray, where: np.ndarray) -> float | None:
    return float(values[where].mean()) if where.any() else None


def estimate_branch(branch_id: int, errors: PixelErrors, gain: float, support: float | None) -> QualityRecord:
    """A branch's score, the mean over its pixels of e: the photometric error where matched, the neighbour
    error near a sure match, else the gain times the geometric error. The geometric error sees noise and
    outliers but not a wrong depth that a smoothing made smooth; the gain carries over what the matched
    pixels show of that, and never lowers the noise the disparity's precision predicts."""
    matched, near = errors.matched, errors.near
    far = ~matched & ~near
    error = np.where(matched, errors.photometric, np.where(near, errors.neighbour, gain * errors.geometric))
    return QualityRecord(
        id=branch_id,
        est_mask_mae_mm=float(error.mean()),
        est_photometric_mae_mm=_mean(errors.photometric, matched),
        est_neighbour_mae_mm=_mean(errors.neighbour, near),
        est_geometric_mae_mm=_mean(gain * errors.geometric, far),
        est_matched_share=float(matched.mean()),
        est_neighbour_share=float(near.mean()),
        est_confirmed_share=_mean(errors.confirmed, matched),
        est_geometric_gain=gain,
        support=support,
    )
