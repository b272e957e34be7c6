"""The branches' colours, one per id, the same in every figure, file and viewer."""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["branch_colours", "track_rgb"]


def branch_colours(ids: np.ndarray) -> np.ndarray:
    """RGB colours in [0, 1], one per branch id, stable across figures and versions.

    Hues step by the golden angle (0.618 of a turn) from id to id, so any
    few consecutive ids are far apart on the colour wheel; saturation and
    value are fixed high, so no branch is grey ("before", "invalid").
    """
    hues = (np.asarray(ids, dtype=np.float64).reshape(-1) * 0.6180339887498949) % 1.0
    if not hues.size:
        return np.zeros((0, 3))
    hsv = np.stack([hues * 180.0, np.full(hues.shape, 200.0), np.full(hues.shape, 215.0)], axis=-1)
    rgb = cv2.cvtColor(np.rint(hsv).astype(np.uint8).reshape(-1, 1, 3), cv2.COLOR_HSV2RGB).reshape(-1, 3)
    return rgb.astype(np.float64) / 255.0


def track_rgb(track_id: int) -> np.ndarray:
    """A track's colour as uint8 RGB, as the figures draw it (for files and viewers beside them)."""
    return np.rint(255 * branch_colours(np.array([track_id]))[0]).astype(np.uint8)
