"""SAM-like masks [Kir23]_ of the scene's branches, with the defects the paper's Versions 2-4
remove: boundary growth, foliage fragments, overlaps at crossings, low scores.

References
----------
.. [Kir23] A. Kirillov et al., "Segment Anything", ICCV 2023 (the masks that
   ``sam_masks`` imitate).
"""

from __future__ import annotations

import math
from typing import Any, Callable

import cv2
import numpy as np

from stages.samples._layout import _FAR_TREE, _SKY, _TRUNK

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
    errors: bool = False,
    error_rng: np.random.Generator | None = None,
    shadow: np.ndarray | None = None,
    thin: list[bool] | None = None,
    tips: list[tuple[float, float]] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[str, ...], set[int]]:
    """Imperfect masks with the error families of [Lin26]_'s Introduction, and with ``errors`` a segmenter's
    errors both ways (:func:`_segmenter_errors`; ``error_rng``: a sequence's, whose errors follow the
    branches, :class:`_Choices`).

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
    (``reference_width`` of the source, :mod:`dagpipe.model.units`).

    Returns the masks, scores, the branch each imitates (-1: none), each
    mask's errors (``+``-joined) and the branches left without a mask.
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

    labels = ["grown"] * len(masks)
    missed: set[int] = set()
    if errors and masks:
        missed = _segmenter_errors(
            masks,
            scores,
            ids,
            labels,
            instance_masks,
            semantic,
            shadow,
            thin or [False] * len(instance_masks),
            tips,
            px,
            rng,
            _Choices(rng, error_rng, len(instance_masks)),
        )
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
        labels.append("duplicate")
    sizes = [int(np.count_nonzero(obj == clump)) for clump, _ in touching]
    if any(sizes):
        blob = (obj == touching[int(np.argmax(sizes))][0]).astype(np.uint8)
        masks.append(cv2.dilate(blob, np.ones((3, 3), np.uint8)).astype(bool))
        scores.append(rng.uniform(*_SAM_LOW_SCORES))
        ids.append(-1)
        labels.append("foliage")

    order = rng.permutation(len(masks))
    stack = np.stack(masks)[order] if masks else np.zeros((0, height, width), bool)
    return (
        stack,
        np.asarray(scores, np.float32)[order],
        np.asarray(ids, np.int64)[order],
        tuple(labels[i] for i in order),
        missed,
    )


def _principal(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The pixels of a mask (rows, cols) and their coordinate along its principal image direction."""
    rows, cols = np.nonzero(mask)
    centred = np.stack([rows, cols], 1) - np.array([rows.mean(), cols.mean()])
    major = np.linalg.eigh(centred.T @ centred)[1][:, -1]
    return np.stack([rows, cols], 1), centred @ major


class _Choices:
    """How :func:`_segmenter_errors` chooses what errs and by how much.

    For one scene, by the stream's next draws. For a sequence (``keys``, a stream of the scene's seed),
    by values drawn once per branch and kind of error, so that the same branch errs the same way in every
    frame whatever else is in view (a branch hard to segment stays so); the scores and the false
    positives' places still come from each frame's stream.
    """

    _KINDS = 4  # twig missed, merge, tip, split

    def __init__(self, rng: np.random.Generator, keys: np.random.Generator | None, n_branches: int) -> None:
        self.rng = rng
        self.keyed = keys is not None
        if keys is not None:
            self.order = keys.random((self._KINDS, max(n_branches, 1)))
            self.amount = keys.random((self._KINDS, max(n_branches, 1)))
            self.coins = keys.random(self._KINDS)

    def coin(self, kind: int) -> float:
        return float(self.coins[kind]) if self.keyed else float(self.rng.random())

    def pick(self, kind: int, candidates: list, branches: Callable[[Any], list[int]]) -> Any:
        """One of ``candidates`` (each standing for the branches ``branches`` gives)."""
        if not self.keyed:
            return candidates[int(self.rng.integers(len(candidates)))]
        return min(candidates, key=lambda c: sum(float(self.order[kind, b]) for b in branches(c)))

    def uniform(self, kind: int, low: float, high: float, branch: int) -> float:
        return low + (high - low) * float(self.amount[kind, branch]) if self.keyed else float(self.rng.uniform(low, high))


def _segmenter_errors(
    masks: list[np.ndarray],
    scores: list[float],
    ids: list[int],
    labels: list[str],
    instance_masks: np.ndarray,
    semantic: np.ndarray,
    shadow: np.ndarray | None,
    thin: list[bool],
    tips: list[tuple[float, float]] | None,
    px,
    rng: np.random.Generator,
    choose: _Choices,
) -> set[int]:
    """A segmenter's errors in both directions, applied to the branch masks in place; returns the branches missed.

    Each with its truth kept: a twig missed (a thin branch's mask dropped,
    in half of the scenes that have one); two crossing branches merged
    into one mask (imitating the branch holding more of it); a tip missing
    (the mask's pixels within 25-45 % of its length of the branch's tip
    end removed); a branch split into two masks at 35-65 % of its length
    (both imitating it); and two confident false positives (scores
    0.72-0.88, above s_k > 0.7): the largest cast shadow on the trunk, and
    a patch of the trunk 40-80 px across.
    """
    height, width = semantic.shape
    missed: set[int] = set()
    twigs = [i for i in range(len(masks)) if thin[ids[i]]]
    if twigs and choose.coin(0) < 0.5:
        drop = choose.pick(0, twigs, lambda i: [ids[i]])
        missed.add(ids[drop])
        for seq in (masks, scores, ids, labels):
            del seq[drop]
    crossing = [(i, j) for i in range(len(masks)) for j in range(i + 1, len(masks)) if (masks[i] & masks[j]).any()]
    if crossing:
        i, j = choose.pick(1, crossing, lambda pair: [ids[pair[0]], ids[pair[1]]])
        union = masks[i] | masks[j]
        keep, other = (i, j) if (union & instance_masks[ids[i]]).sum() >= (union & instance_masks[ids[j]]).sum() else (j, i)
        masks[keep], labels[keep] = union, "grown+merged"
        for seq in (masks, scores, ids, labels):
            del seq[other]
    candidates = [i for i in range(len(masks)) if labels[i] == "grown"]
    if candidates and tips is not None:
        k = choose.pick(2, candidates, lambda i: [ids[i]])
        pixels, along = _principal(masks[k])
        cut = choose.uniform(2, 0.25, 0.45, ids[k]) * (along.max() - along.min())
        tip_v, tip_u = tips[ids[k]][1], tips[ids[k]][0]
        near_tip = np.hypot(pixels[:, 0] - tip_v, pixels[:, 1] - tip_u) < cut
        if 0 < near_tip.sum() < len(pixels):
            masks[k][pixels[near_tip, 0], pixels[near_tip, 1]] = False
            labels[k] = "grown+tip_missing"
    candidates = [i for i in range(len(masks)) if labels[i] == "grown" and not thin[ids[i]]]
    if candidates:
        k = choose.pick(3, candidates, lambda i: [ids[i]])
        pixels, along = _principal(masks[k])
        second = along > np.quantile(along, choose.uniform(3, 0.35, 0.65, ids[k]))
        part = np.zeros((height, width), bool)
        part[pixels[second, 0], pixels[second, 1]] = True
        masks[k] = masks[k] & ~part
        labels[k] = "grown+split"
        masks.append(part)
        scores.append(rng.uniform(*_SAM_HIGH_SCORES))
        ids.append(ids[k])
        labels.append("grown+split")
    if shadow is not None:
        cast = (shadow & (semantic == _TRUNK)).astype(np.uint8)
        cast = cv2.morphologyEx(cast, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
        count, label, stats, _ = cv2.connectedComponentsWithStats(cast, connectivity=8)
        if count > 1:
            biggest = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
            if stats[biggest, cv2.CC_STAT_AREA] >= px(20.0) ** 2:
                masks.append(label == biggest)
                scores.append(rng.uniform(0.72, 0.88))
                ids.append(-1)
                labels.append("shadow")
    trunk = (semantic == _TRUNK).astype(np.uint8)
    if trunk.any():
        radius = px(rng.uniform(20.0, 40.0))
        inside = cv2.distanceTransform(trunk, cv2.DIST_L2, 5) >= radius
        if inside.any():
            rows, cols = np.nonzero(inside)
            pick = int(rng.integers(len(rows)))
            yy, xx = np.ogrid[:height, :width]
            masks.append(((yy - rows[pick]) ** 2 + (xx - cols[pick]) ** 2 <= radius**2) & trunk.astype(bool))
            scores.append(rng.uniform(0.72, 0.88))
            ids.append(-1)
            labels.append("trunk")
    return missed
