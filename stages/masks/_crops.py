"""Bounding-box crops of masks and their distance transforms, the ground every refinement works on.

Conventions of every mask function (``stages.masks``): a mask is a 2-D
``bool`` array ``(H, W)``; a stack of masks is ``(K, H, W)``; the image is
RGB ``uint8`` ``(H, W, 3)``; work is done on each mask's bounding-box crop
(padded where an operation needs it), so cost scales with the branch, not
the frame; inputs are never modified and new arrays are returned. What lies
beyond the image is ``frame_edge``: ``"open"`` (default) takes a mask that
touches the frame edge to go on beyond it, so it is not eroded from that
edge and its distance transform ignores it, as OpenCV's erosion (its
default border value) and scipy's ``distance_transform_edt`` do;
``"background"`` counts the outside as background, which strips an extra
band off every branch that leaves the picture.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Literal

import cv2
import numpy as np

from stages._validate import check_int, check_mask

__all__ = ["Box", "FrameEdge", "mask_bbox", "squared_distance"]


Box = tuple[slice, slice]


FrameEdge = Literal["open", "background"]


def mask_bbox(mask: np.ndarray, *, pad: int = 0) -> Box | None:
    """Bounding box of a mask's True pixels, grown by `pad` and clipped.

    Parameters
    ----------
    mask : (H, W) ndarray of bool
        The mask.
    pad : int, optional
        Margin added on every side before clipping to the frame.

    Returns
    -------
    box : tuple of two slices or None
        ``(rows, cols)`` such that ``mask[box]`` holds every True pixel;
        None when the mask is empty.

    Examples
    --------
    >>> m = np.zeros((5, 6), bool); m[1:3, 2] = True
    >>> mask_bbox(m, pad=1)
    (slice(0, 4, None), slice(1, 4, None))
    """
    check_mask(mask)
    pad = check_int(pad, "pad", minimum=0)
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return None
    cols = np.flatnonzero(mask[rows[0] : rows[-1] + 1].any(axis=0))
    height, width = mask.shape
    return (
        slice(max(int(rows[0]) - pad, 0), min(int(rows[-1]) + 1 + pad, height)),
        slice(max(int(cols[0]) - pad, 0), min(int(cols[-1]) + 1 + pad, width)),
    )


def _paste(shape: tuple[int, int], box: Box, crop: np.ndarray) -> np.ndarray:
    out = np.zeros(shape, dtype=bool)
    out[box] = crop
    return out


@lru_cache(maxsize=64)
def _ellipse(radius: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))


def squared_distance(crop: np.ndarray) -> np.ndarray:
    """D^2 (int64) at the crop's pixels, 0 elsewhere: D the exact Euclidean distance to the nearest background
    pixel, the crop's outside counting as background.

    OpenCV's precise distance transform (Felzenszwalb and Huttenlocher's
    algorithm) gives D in float32; D^2 is an integer below 2^24 for any crop
    of an image, which rounding the square of that float gives back exactly,
    whatever rounding OpenCV's vector code did.
    """
    framed = cv2.copyMakeBorder(crop.view(np.uint8), 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=0)
    distance = cv2.distanceTransform(framed, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)[1:-1, 1:-1].astype(np.float64)
    return np.rint(distance * distance).astype(np.int64)


def _squared_distance(crop: np.ndarray, limit: int, box: Box, shape: tuple[int, int], frame_edge: FrameEdge) -> np.ndarray:
    """``min(D^2, limit^2)`` (int32) at the pixels of the crop ``box`` of a frame of ``shape`` (see
    :func:`squared_distance`), what lies beyond the frame being ``frame_edge``; every caller compares D with a
    radius of at most ``limit``."""
    framed, inner = _framed(crop, box, shape, limit, frame_edge)
    return np.minimum(squared_distance(framed)[inner], limit * limit).astype(np.int32)


def _framed(crop: np.ndarray, box: Box, shape: tuple[int, int], margin: int, frame_edge: FrameEdge) -> tuple[np.ndarray, Box]:
    """The crop as uint8 with a ``margin`` of foreground on the sides where it meets the frame's edge, when
    ``frame_edge`` is ``"open"``, and the slices of the crop within it; the crop itself when nothing is open."""
    if frame_edge not in ("open", "background"):
        raise ValueError(f"frame_edge must be 'open' or 'background', got {frame_edge!r}")
    rows, cols = box
    at_edge = ((rows.start == 0, rows.stop == shape[0]), (cols.start == 0, cols.stop == shape[1]))
    image = crop.astype(np.uint8)
    if frame_edge == "background" or margin == 0 or not any(any(pair) for pair in at_edge):
        return image, (slice(None), slice(None))
    fill = tuple(tuple(int(edge) for edge in pair) for pair in at_edge)
    padded = np.pad(image, margin, constant_values=fill)
    return padded, (slice(margin, margin + crop.shape[0]), slice(margin, margin + crop.shape[1]))
