"""The ``segment`` node's file backend, and the confidence filter s_k > 0.7."""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field

from dagpipe import Config, stage
from dagpipe.errors import InputError

from ._config import Fraction, InputFile
from ._mask_files import read_masks
from .types import GroundTruth, MaskSet, StereoPair


class MasksFromFileConfig(Config):
    path: InputFile = Field(None, description="masks file: COCO RLE .json, instance-label .png or .npz (masks, scores)")
    sample: Literal["motorcycle"] | None = Field(None, description="the masks bundled with a sample instead of a file")
    default_score: Fraction = Field(1.0, description="score of masks whose file has none (label PNGs)")
    prompt: str = Field("", description="what the masks show, kept with them")
    allow_empty: bool = Field(False, description="accept a file with no masks (otherwise an error: usually a wrong file)")


def _bundled(sample: str) -> str:
    from ._motorcycle import MOTORCYCLE_MASKS

    return str(MOTORCYCLE_MASKS)


@stage("masks_from_file", outputs={"masks": MaskSet})
def masks_from_file(config: MasksFromFileConfig, stereo: StereoPair) -> MaskSet:
    """Branch masks with scores from a file, checked against the image size."""
    if config.path is None and config.sample is None:
        raise InputError("give a masks file in 'path' (or a bundled 'sample')", field="path")
    path = config.path or _bundled(config.sample)
    masks, scores = read_masks(path, image_shape=stereo.shape, default_score=config.default_score)
    if masks.shape[0] == 0 and not config.allow_empty:
        raise InputError("the masks file holds no mask; give the right file or set allow_empty: true", field="path", file=str(path))
    return MaskSet(
        masks=np.ascontiguousarray(masks, dtype=bool),
        scores=np.asarray(scores, dtype=np.float32),
        ids=np.arange(masks.shape[0], dtype=np.int32),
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
    pass


@stage("scene_masks", outputs={"masks": MaskSet})
def scene_masks(config: SceneMasksConfig, truth: GroundTruth) -> MaskSet:
    """The segmenter imitation a sample scene ships with (SAM-like masks with scores).

    Synthetic and benchmark scenes know their objects, and derive masks with
    a segmenter's typical defects from them (see the ``stereo`` samples).
    """
    if truth is None:
        raise InputError(
            "this stereo input has no scene masks (only bundled samples do); "
            "use the 'masks_from_file' stage for the segment node",
            field="truth",
        )
    return truth.proposals
