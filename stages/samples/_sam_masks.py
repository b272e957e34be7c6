"""SAM-like masks [Kir23]_ of the scene's branches, with the defects the paper's Versions 2-4
remove: boundary growth, foliage fragments, overlaps at crossings, low scores.

References
----------
.. [Kir23] A. Kirillov et al., "Segment Anything", ICCV 2023 (the masks that
   ``sam_masks`` imitate).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from stages.samples._layout import _FAR_TREE, _SKY

__all__ = []


# Ranges, in full-scale pixels, of the SAM-like defects: boundary growth into
# the background, reach into a touching foliage clump, reach into a crossing
# branch, and the cell of the smooth field that makes the growth irregular.
_SAM_GROWTH_PX = (2.0, 6.0)


_SAM_FOLIAGE_PX = (15.0, 40.0)


_SAM_OVERLAP_PX = (3.0, 10.0)


_SAM_FIELD_CELL_PX = 40.0


_SAM_HIGH_SCORES = (0.75, 0.98)


_SAM_LOW_SCORES = (0.35, 0.68)


def _smooth_field(rng: np.random.Generator, shape: tuple[int, int], cell: float) -> np.ndarray:
    """Random field in [0, 1] varying over about ``cell`` pixels."""
    grid = rng.random((math.ceil(shape[0] / cell) + 2, math.ceil(shape[1] / cell) + 2))
    return np.clip(cv2.resize(grid, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC), 0.0, 1.0)


def _imitate_sam(
    instance_masks: np.ndarray,
    obj: np.ndarray,
    semantic: np.ndarray,
    touching: list[tuple[int, int]],
    *,
    scale: float,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Imperfect masks with the error families of [Lin26]_'s Introduction.

    Each visible branch k gets ``M_k`` = its true mask, plus background (sky
    or far-tree) pixels within a growth distance that wanders smoothly
    between 2 px and a per-mask maximum in 4-6 px, plus the pixels of each
    foliage clump touching it within 15-40 px, plus the pixels of any
    adjoining branch within 3-10 px of it (so both masks at a crossing claim
    them); scores in 0.75-0.98. Then two masks the ``s_k > 0.7`` filter must
    drop: the most visible foliage clump (id -1) and a duplicate of half of
    one branch's mask (its id), scores 0.35-0.68. Distances are full-scale
    pixels times ``scale``, at least one pixel, so they keep their ratio to
    the paper's r_e = 15 px at any scale: the pipeline's pixel fields are
    given for the 1920-px frame and converted by the same ``scale``
    (``reference_width`` of the source, :mod:`dagpipe.units`).
    """
    height, width = semantic.shape

    def px(full: float) -> float:
        return max(1.0, full * scale)

    background = (semantic == _SKY) | (semantic == _FAR_TREE)
    masks, scores, ids = [], [], []
    for k, inst in enumerate(instance_masks):
        rows, cols = np.nonzero(inst)
        if not len(rows):
            continue
        lo = px(_SAM_GROWTH_PX[0])
        grow = px(rng.uniform(sum(_SAM_GROWTH_PX) / 2, _SAM_GROWTH_PX[1]))
        reach_f, reach_o = px(rng.uniform(*_SAM_FOLIAGE_PX)), px(rng.uniform(*_SAM_OVERLAP_PX))
        pad = math.ceil(max(grow, reach_f, reach_o)) + 2
        box = (
            slice(max(rows.min() - pad, 0), min(rows.max() + pad + 1, height)),
            slice(max(cols.min() - pad, 0), min(cols.max() + pad + 1, width)),
        )
        crop = inst[box]
        dist = cv2.distanceTransform((~crop).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        reach_g = lo + (grow - lo) * _smooth_field(rng, crop.shape, px(_SAM_FIELD_CELL_PX))
        mask = crop | ((dist <= reach_g) & background[box])
        for clump, host in touching:
            if host == k:
                mask |= (obj[box] == clump) & (dist <= reach_f)
        for j, other in enumerate(instance_masks):
            if j != k and (other[box] & (dist <= 1.5)).any():
                mask |= other[box] & (dist <= reach_o)
        full = np.zeros((height, width), bool)
        full[box] = mask
        masks.append(full)
        scores.append(rng.uniform(*_SAM_HIGH_SCORES))
        ids.append(k)

    if masks:
        pick = int(rng.integers(len(masks)))
        rows, cols = np.nonzero(masks[pick])
        centred = np.stack([rows, cols], 1) - np.array([rows.mean(), cols.mean()])
        major = np.linalg.eigh(centred.T @ centred)[1][:, -1]
        keep = centred @ major > 0
        half = np.zeros((height, width), bool)
        half[rows[keep], cols[keep]] = True
        masks.append(half)
        scores.append(rng.uniform(*_SAM_LOW_SCORES))
        ids.append(ids[pick])
    sizes = [np.count_nonzero(obj == clump) for clump, _ in touching]
    if sizes and max(sizes):
        blob = (obj == touching[int(np.argmax(sizes))][0]).astype(np.uint8)
        masks.append(cv2.dilate(blob, np.ones((3, 3), np.uint8)).astype(bool))
        scores.append(rng.uniform(*_SAM_LOW_SCORES))
        ids.append(-1)

    order = rng.permutation(len(masks))
    stack = np.stack(masks)[order] if masks else np.zeros((0, height, width), bool)
    return stack, np.asarray(scores, np.float32)[order], np.asarray(ids, np.int64)[order]
