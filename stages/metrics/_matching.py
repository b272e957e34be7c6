"""Mask-restricted matching: each branch's pixels matched into the right image with windows that hold only
the branch's own pixels.

A square window centred on a pixel of a thin branch is mostly background, so an ordinary block match (and a
semi-global one, whose data term is such a window) finds the background's disparity there, or a blend. Here
the window's sums run over the pixels of the branch's mask alone: the zero-normalised cross-correlation
(ZNCC) of left pixels q ∈ W(p) ∩ M with right pixels q - (d, 0),

.. math:: \\rho(p, d) = \\frac{\\sum (I_L - \\bar I_L)(I_R - \\bar I_R)}
          {\\sqrt{\\sum (I_L - \\bar I_L)^2 \\sum (I_R - \\bar I_R)^2}},

which is invariant to a gain and an offset between the two cameras' exposures. Every sum comes from
summed-area tables of the masked images, so a disparity costs a few passes over the tile, whatever the
window's side.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from stages.types import Box

__all__ = ["Peaks", "masked_zncc", "peaks"]

UNMATCHED = -2.0
"""The score of a pixel at a disparity it cannot be matched at (its window leaves the right image, or is flat)."""

_MIN_VARIANCE = 0.25
"""Grey-level variance per window pixel (8-bit levels squared) below which a window is flat: no match."""


def masked_zncc(left: np.ndarray, right: np.ndarray, mask: np.ndarray, box: Box, tile: Box, half: int, low: int, high: int) -> np.ndarray:
    """ZNCC of each pixel of ``mask`` (a crop at ``box``) inside ``tile`` (a box of the frame; the pixels in
    ``np.nonzero`` order of ``mask`` cut to the tile) at disparities ``low .. high``, as an
    (n, high - low + 1) float32 array; :data:`UNMATCHED` where a window of side 2·half + 1 leaves the right
    image, holds fewer than half + 1 mask pixels or is flat.

    ``left`` and ``right`` are grey images (float32) centred on mid-grey (value - 128: the sums of squares then
    cancel little in the variances). Window pixels outside the mask do not count, on either
    side: the right window is the left one's mask pixels shifted by the disparity. The sums are summed-area tables
    of the tile grown by the window, so a tile of a thin diagonal branch costs far less than its whole box.
    """
    from stages.metrics import _kernels  # lazy, for start-up: numba

    if low < 0:
        raise ValueError(f"the search starts at disparity {low}: it must not be negative")
    height, width = left.shape
    y0, x0 = max(tile.y0 - half, box.y0), max(tile.x0 - half, box.x0)
    y1, x1 = min(tile.y1 + half, box.y1), min(tile.x1 + half, box.x1)
    weight = mask[y0 - box.y0 : y1 - box.y0, x0 - box.x0 : x1 - box.x0].astype(np.float32)
    grey = left[y0:y1, x0:x1]
    rows, cols = np.nonzero(mask[tile.y0 - box.y0 : tile.y1 - box.y0, tile.x0 - box.x0 : tile.x1 - box.x0])
    rows, cols = rows + tile.y0 - y0, cols + tile.x0 - x0
    side = 2 * half + 1

    def window_sum(image: np.ndarray) -> np.ndarray:
        return cv2.boxFilter(image, cv2.CV_64F, (side, side), normalize=False, borderType=cv2.BORDER_CONSTANT)[rows, cols]

    count = window_sum(weight)
    weighted = weight * grey
    sum_left = window_sum(weighted)
    var_left = window_sum(weighted * grey) - sum_left**2 / np.maximum(count, 1)
    count[count < half + 1] = 0.0  # too few of the mask's pixels in the window to match
    scores = np.full((rows.size, high - low + 1), UNMATCHED, np.float32)
    _kernels.masked_zncc(grey, right, weight, y0, x0, rows, cols, half, low, count, sum_left, var_left, _MIN_VARIANCE, scores)
    return scores


@dataclass(frozen=True)
class Peaks:
    """Each pixel's best match: its disparity (sub-pixel), its score, the gap to the best score away from
    it, and whether it lies inside the search (a best at either end is no peak)."""

    disparity: np.ndarray
    score: np.ndarray
    gap: np.ndarray
    interior: np.ndarray


def peaks(scores: np.ndarray, low: int, exclusion: int) -> Peaks:
    """The best disparity of each row of ``scores`` (disparities ``low ..``), refined to a sub-pixel by the
    parabola through it and its two neighbours; ``gap`` is its score less the best score more than
    ``exclusion`` disparities away (the second peak; 0 where no disparity away was scored: nothing says the
    peak is alone). A best at either end of the search, or beside an unscored disparity, is no peak."""
    n, span = scores.shape
    rows = np.arange(n)
    best = np.argmax(scores, axis=1)
    score = scores[rows, best].astype(np.float64)
    before = scores[rows, np.maximum(best - 1, 0)].astype(np.float64)
    after = scores[rows, np.minimum(best + 1, span - 1)].astype(np.float64)
    interior = (best > 0) & (best < span - 1) & (score > UNMATCHED) & (before > UNMATCHED) & (after > UNMATCHED)
    curvature = before - 2.0 * score + after
    fit = interior & (curvature < 0)
    offset = np.zeros(n)
    offset[fit] = 0.5 * (before[fit] - after[fit]) / curvature[fit]
    away = np.abs(np.arange(span)[None, :] - best[:, None]) > exclusion
    second = np.where(away, scores, UNMATCHED).max(axis=1)
    gap = np.where(second > UNMATCHED, score - second, 0.0)
    return Peaks(low + best + np.clip(offset, -0.5, 0.5), score, gap, interior)
