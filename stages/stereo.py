"""The ``stereo`` input: a rectified pair with calibration, from files or a bundled sample."""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field

from dagpipe import Config, stage
from dagpipe.errors import InputError

from ._config import InputFile
from ._stereo_io import CALIBRATION_KEYS, check_calibration, check_pair, dataset_pairs, read_calibration, read_image
from .types import Calibration, GroundTruth, MaskSet, StereoPair


class StereoConfig(Config):
    sample: Literal["synthetic", "motorcycle"] | None = Field(
        None,
        description="a bundled sample instead of files: 'synthetic' (rendered forestry scene with ground truth) "
        "or 'motorcycle' (Middlebury 2014, from scikit-image)",
    )
    seed: int = Field(0, ge=0, description="synthetic: scene seed")
    scale: float = Field(1.0, ge=0.05, le=1.0, description="synthetic: image size and intrinsics x scale (1 = 1920x1080, fx 1120)")
    supersample: int = Field(3, ge=1, le=7, description="synthetic: odd sub-pixel rays per axis (anti-aliasing)")
    noise_sigma: float = Field(2.0, ge=0.0, le=50.0, description="synthetic: sensor noise (8-bit levels)")
    left: InputFile = Field(None, description="left image file (rectified)")
    right: InputFile = Field(None, description="right image file (rectified)")
    calibration: InputFile = Field(
        None, description="calibration file: Middlebury calib.txt, or YAML/JSON with fx, fy, cx, cy, baseline_mm[, doffs]"
    )
    fx: float | None = Field(None, gt=0, description="focal length x (px), instead of a calibration file")
    fy: float | None = Field(None, gt=0, description="focal length y (px); default fx")
    cx: float | None = Field(None, description="principal point x (px)")
    cy: float | None = Field(None, description="principal point y (px)")
    baseline_mm: float | None = Field(None, gt=0, description="stereo baseline (mm)")
    doffs: float = Field(0.0, description="principal point x difference right - left (px)")
    allow_gray: bool = Field(False, description="accept grayscale images (as three equal channels)")
    dataset: InputFile = Field(
        None,
        description="many frames: a folder of image pairs named by left_pattern/right_pattern, or a list file "
        "with 'LEFT RIGHT [NAME]' per line (paths relative to it); one calibration for all frames",
    )
    left_pattern: str = Field("{frame}_left.png", description="dataset folder: left image path, {frame} is the frame name")
    right_pattern: str = Field("{frame}_right.png", description="dataset folder: right image path of the same frame")
    frame_glob: str = Field("*", description="dataset folder: the frame names to take (a glob)")
    frames: int | None = Field(
        None, ge=1, le=100_000, description="synthetic: this many frames, seeds seed, seed+1, ...; dataset: at most this many"
    )

    def dataset_frames(self) -> list[tuple[str, dict[str, object]]] | None:
        """One ``(name, config updates)`` per frame (see :mod:`dagpipe.dataset`), or None for one pair.

        Folder frames are found by globbing ``left_pattern`` with ``{frame}``
        replaced by ``frame_glob`` and taken in natural order of their names
        (frame2 before frame10); every left image needs its right image.
        """
        if self.dataset is None:
            if self.frames is None:
                return None
            if self.sample != "synthetic":
                raise InputError("'frames' needs 'sample: synthetic' or a 'dataset'", field="frames")
            return [(f"seed{self.seed + i}", {"frames": None, "seed": self.seed + i}) for i in range(self.frames)]
        if self.sample is not None:
            raise InputError("give either a 'sample' or a 'dataset', not both", field="dataset")
        pairs = dataset_pairs(self.dataset, self.left_pattern, self.right_pattern, self.frame_glob)
        return [
            (name, {"dataset": None, "frames": None, "left": str(left), "right": str(right)})
            for name, left, right in pairs[: self.frames]
        ]


def _calibration(config: StereoConfig) -> Calibration:
    if config.calibration:
        values = read_calibration(config.calibration)
        file = config.calibration
    else:
        values = {"fx": config.fx, "fy": config.fy if config.fy is not None else config.fx, "cx": config.cx,
                  "cy": config.cy, "baseline_mm": config.baseline_mm, "doffs": config.doffs}
        for key in CALIBRATION_KEYS:
            if values[key] is None:
                raise InputError(f"give '{key}' (or a 'calibration' file)", field=key)
        file = None
    check_calibration(values, file=file)
    return Calibration(**{k: float(values[k]) for k in CALIBRATION_KEYS})


def _motorcycle() -> tuple[StereoPair, GroundTruth]:
    from ._motorcycle import derive_motorcycle_masks, read_motorcycle
    from .depth import disparity_to_depth

    sample = read_motorcycle()
    calib = Calibration(**sample["calibration"])
    disparity = sample["gt_disparity"]
    masks, scores, truth_masks = derive_motorcycle_masks(disparity, sample["left"])
    ids = np.arange(len(masks), dtype=np.int32)
    truth = GroundTruth(
        depth_mm=disparity_to_depth(disparity, calib),
        disparity=disparity,
        instance_masks=truth_masks,
        branches=[{"id": int(i), "thin": False} for i in ids],
        proposals=MaskSet(masks, scores, ids, "objects derived from ground truth"),
        proposal_instance=ids,
        calibration=calib,
    )
    return StereoPair(sample["left"], sample["right"], calib, "motorcycle"), truth


def _synthetic(config: StereoConfig) -> tuple[StereoPair, GroundTruth]:
    from ._synthetic import render_forest_scene

    try:
        scene = render_forest_scene(
            seed=config.seed, scale=config.scale, supersample=config.supersample, noise_sigma=config.noise_sigma
        )
    except ValueError as exc:
        raise InputError(str(exc), field="supersample" if "supersample" in str(exc) else "scale") from None
    calib = Calibration(**{k: float(scene.calibration[k]) for k in CALIBRATION_KEYS})
    ids = np.arange(len(scene.sam_masks), dtype=np.int32)
    truth = GroundTruth(
        depth_mm=scene.depth_mm,
        disparity=scene.disparity,
        instance_masks=scene.instance_masks,
        branches=scene.branches,
        proposals=MaskSet(scene.sam_masks, scene.sam_scores.astype(np.float32), ids, "tree branch (simulated SAM)"),
        proposal_instance=scene.sam_ids.astype(np.int32),
        calibration=calib,
    )
    return StereoPair(scene.left, scene.right, calib, f"synthetic-{config.seed}"), truth


@stage("stereo", outputs={"pair": StereoPair, "truth": GroundTruth | None})
def stereo(config: StereoConfig) -> dict[str, object]:
    """A rectified stereo pair with calibration (fx, fy, cx, cy, baseline_mm, doffs).

    From ``left``/``right`` image files plus a ``calibration`` file or the
    calibration fields, or from a bundled ``sample``:

    - ``synthetic``: a Radiata-pine-like scene ray-traced for the paper's
      ZED Mini camera (1920x1080, fx = fy = 1120 px, B = 63 mm, times
      ``scale``), deterministic from ``seed``: tapered, curved, textured
      branches at 1-2 m (thick ones, thin ones under 30 px, crossings),
      needle clumps, distant trees, bright sky, anti-aliased silhouettes
      and sensor noise;
    - ``motorcycle``: the Middlebury 2014 pair shipped with scikit-image.

    The ``truth`` output carries the sample's ground truth (depth,
    disparity, instance masks, branch geometry) and its SAM-like masks;
    it is None for user files.
    """
    if config.sample is not None:
        pair, truth = _synthetic(config) if config.sample == "synthetic" else _motorcycle()
        return {"pair": pair, "truth": truth}
    if not config.left or not config.right:
        missing = "left" if not config.left else "right"
        raise InputError("give both 'left' and 'right' image files, or a 'sample'", field=missing)
    left = read_image(config.left, field="left", allow_gray=config.allow_gray)
    right = read_image(config.right, field="right", allow_gray=config.allow_gray)
    check_pair(left, right, left_file=config.left, right_file=config.right)
    return {"pair": StereoPair(left, right, _calibration(config), config.left), "truth": None}
