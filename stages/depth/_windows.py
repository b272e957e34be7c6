"""The array every implementation of the window statistics reads (:func:`stages.depth._statistics._local_stats`)."""

from __future__ import annotations

import numpy as np

__all__ = ["padded_for_windows"]


def padded_for_windows(values: np.ndarray, valid: np.ndarray, radius: int, right: int = 0) -> np.ndarray:
    """``values`` at the ``valid`` pixels, float32, +inf elsewhere and on a ``radius`` border (``right`` more
    columns on the right): every pixel's window lies inside it, and invalid entries sort after every valid one."""
    h, w = valid.shape
    padded = np.full((h + 2 * radius, w + 2 * radius + right), np.inf, dtype=np.float32)
    padded[radius : radius + h, radius : radius + w][valid] = values[valid]
    return padded
