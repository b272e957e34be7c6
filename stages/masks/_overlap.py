"""The overlap arbitration of V4 of the paper: a pixel claimed by several masks goes to the one whose
colour model it fits best."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from stages.masks._colour import ColorModel, _check_lab, mahalanobis
from stages.masks._crops import mask_bbox

__all__ = ["overlap_resolve"]


def _contested(masks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows and columns of the pixels claimed by two or more masks."""
    boxes = [mask_bbox(m) for m in masks]
    spans = np.array(
        [(b[0].start, b[0].stop, b[1].start, b[1].stop) for b in boxes if b is not None],
        dtype=np.int64,
    ).reshape(-1, 4)
    top = np.maximum.outer(spans[:, 0], spans[:, 0])
    bottom = np.minimum.outer(spans[:, 1], spans[:, 1])
    left = np.maximum.outer(spans[:, 2], spans[:, 2])
    right = np.minimum.outer(spans[:, 3], spans[:, 3])
    pairs = (bottom > top) & (right > left) & np.triu(np.ones_like(top, dtype=bool), 1)
    if not pairs.any():
        empty = np.empty(0, dtype=np.intp)
        return empty, empty
    # Only the box enclosing every pairwise box overlap can hold contested
    # pixels; counts are accumulated there, each mask over its own box only.
    r0, r1 = int(top[pairs].min()), int(bottom[pairs].max())
    c0, c1 = int(left[pairs].min()), int(right[pairs].max())
    count = np.zeros((r1 - r0, c1 - c0), dtype=np.min_scalar_type(len(masks)))
    for m, b in zip(masks, boxes):
        if b is None:
            continue
        y0, y1 = max(b[0].start, r0), min(b[0].stop, r1)
        x0, x1 = max(b[1].start, c0), min(b[1].stop, c1)
        if y1 > y0 and x1 > x0:
            count[y0 - r0 : y1 - r0, x0 - c0 : x1 - c0] += m[y0:y1, x0:x1]
    rows, cols = np.nonzero(count >= 2)
    return rows + r0, cols + c0


def overlap_resolve(masks: np.ndarray, lab: np.ndarray, models: Sequence[ColorModel | None]) -> np.ndarray:
    r"""Give every pixel claimed by several masks to one of them (V4 stage 4).

    Parameters
    ----------
    masks : (K, H, W) ndarray of bool
        Branch masks, possibly overlapping.
    lab : (H, W, 3) ndarray
        CIELAB image, e.g. from :func:`rgb_to_lab`.
    models : sequence of K ColorModel or None
        Each mask's colour model (from :func:`color_validate`).

    Returns
    -------
    resolved : (K, H, W) ndarray of bool
        Pairwise disjoint masks, each a subset of its input, whose union is
        the union of `masks`; uncontested pixels are unchanged.

    Notes
    -----
    .. math:: k^*(x, y) = \arg\min_{k \in \mathcal{O}(x, y)} d_M^{(k)}(x, y)

    where :math:`\mathcal{O}(x, y)` are the masks claiming the pixel. Ties go
    to the lowest index. A claimant whose model is None never wins against
    one with a model; when every claimant is None the lowest index wins.
    :math:`d_M` is evaluated only at contested pixels, for their claimants.
    """
    if not isinstance(masks, np.ndarray) or masks.dtype != np.bool_ or masks.ndim != 3:
        raise ValueError(
            f"masks must be a (K, H, W) bool ndarray, got dtype={getattr(masks, 'dtype', None)} shape={getattr(masks, 'shape', None)}"
        )
    _check_lab(lab, masks.shape[1:])
    models = list(models)
    if len(models) != masks.shape[0]:
        raise ValueError(f"models must hold one entry per mask ({masks.shape[0]}), got {len(models)}")
    for k, model in enumerate(models):
        if model is not None and not isinstance(model, ColorModel):
            raise ValueError(f"models[{k}] must be a ColorModel or None, got {type(model).__name__}")
    resolved = masks.copy()
    rows, cols = _contested(masks)
    if rows.size == 0:
        return resolved
    claims = masks[:, rows, cols]
    colours = lab[rows, cols]
    # Ranking key per (claimant, pixel): d_M for modelled claimants, the
    # largest float for model-less ones, +inf for masks not claiming at all;
    # argmin's first-index rule then settles ties by index.
    key = np.full(claims.shape, np.inf)
    for k, model in enumerate(models):
        claimed = claims[k]
        if not claimed.any():
            continue
        key[k, claimed] = np.finfo(np.float64).max if model is None else mahalanobis(colours[claimed], model)
    winner = np.argmin(key, axis=0)
    resolved[:, rows, cols] = False
    resolved[winner, rows, cols] = True
    return resolved
