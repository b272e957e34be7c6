"""The ``segment`` node's file backend, and the confidence filter s_k > 0.7."""

from __future__ import annotations

from typing import Annotated, Literal

import numpy as np
from pydantic import Field

from dagpipe import Config, FileRef, stage
from dagpipe.errors import InputError
from stages._config import Fraction
from stages.io._images import resize_masks
from stages.io._mask_files import read_masks
from stages.types import MaskSet, SceneTruth, StereoPair


class MasksFromFileConfig(Config):
    path: Annotated[str, FileRef(per_frame=True)] = Field(
        description="masks file: COCO .json (RLE or polygons), instance-label .png (grayscale or palette) or .npz (masks, scores, "
        "ids); in a dataset, {frame} in the path is the frame's name (masks/{frame}.json)"
    )
    default_score: Fraction = Field(1.0, description="score of masks whose file has none (label PNGs)")
    ignore_labels: list[int] | None = Field(
        None,
        description="label PNG values that are not masks; default 0 (background), and an 8-bit image holding 255 beside "
        "other labels (Pascal VOC's void, or a mask) is refused until you say: [0, 255] or [0]",
    )
    prompt: str = Field("", description="what the masks show, kept with them")
    allow_empty: bool = Field(False, description="accept a file with no masks (otherwise an error: usually a wrong file)")


@stage("masks_from_file", outputs={"masks": MaskSet})
def masks_from_file(config: MasksFromFileConfig, stereo: StereoPair) -> MaskSet:
    """Branch masks with scores and ids from a file, checked against the image size.

    The masks keep the ids the file gives them (COCO ``id``, PNG label,
    the ``.npz``'s ``ids``). Masks made for the image files are resized
    with the pair when its source resized the images (``scale``), by
    nearest pixel; masks of any other size are refused.
    """
    expected = stereo.source_shape or stereo.shape
    masks, scores, ids = read_masks(
        config.path,
        image_shape=tuple(expected),  # type: ignore[arg-type]  # a pair's shape is (H, W)
        default_score=config.default_score,
        ignore_labels=None if config.ignore_labels is None else tuple(config.ignore_labels),
    )
    if masks.shape[0] == 0 and not config.allow_empty:
        raise InputError("the masks file holds no mask; give the right file or set allow_empty: true", field="path", file=str(config.path))
    return MaskSet(
        masks=np.ascontiguousarray(resize_masks(masks, stereo.shape), dtype=bool),
        scores=np.asarray(scores, dtype=np.float32),
        ids=ids,
        prompt=config.prompt,
    )


class ScoreFilterConfig(Config):
    threshold: Fraction = Field(0.7, description="keep masks whose score s_k is above this")


@stage("score_filter", outputs={"masks": MaskSet})
def score_filter(config: ScoreFilterConfig, masks: MaskSet) -> MaskSet:
    """Keep the masks with s_k > threshold (0.7 in the paper); ids are kept."""
    keep = masks.scores > config.threshold
    return MaskSet(masks.masks[keep], masks.scores[keep], masks.ids[keep], masks.prompt)


class SceneMasksConfig(Config):
    ids: Literal["per_frame", "video"] = Field(
        "per_frame",
        description="per_frame: ids 1..M in the segmenter's order, new in every frame; video: the imitated object's "
        "index in the truth + 1 (spurious masks after the last), kept across frames as a video segmenter keeps them",
    )


@stage("scene_masks", outputs={"masks": MaskSet})
def scene_masks(config: SceneMasksConfig, truth: SceneTruth) -> MaskSet:
    """The segmenter imitation a bundled scene ships with (SAM-like masks with scores, ids 1..M).

    The synthetic scene and the Motorcycle sample know their objects and
    derive masks with a segmenter's typical defects from them; other
    sources have none (use ``masks_from_file`` or ``sam3``). With ``ids:
    video`` each mask carries the id of the object it imitates (its index
    in the truth + 1), the same in every frame of a sequence, as a video segmenter (SAM3's
    video model) gives its object ids; spurious masks (no object) and a
    second mask of one object take ids after the objects'.
    """
    proposals = truth.proposals
    if config.ids == "per_frame":
        return proposals
    instance = truth.proposal_instance
    spare = iter(range(len(truth.branches) + 1, len(truth.branches) + 1 + len(instance)))
    seen: set[int] = set()
    ids = []
    for k in np.argsort(-proposals.scores, kind="stable"):  # an object's best-scored mask keeps its id
        own = int(instance[k])
        ids.append((k, own + 1 if own >= 0 and own not in seen else next(spare)))
        seen.add(own)
    stable = np.zeros(len(proposals), np.int32)
    for k, value in ids:
        stable[k] = value
    return MaskSet(proposals.masks, proposals.scores, stable, proposals.prompt)
