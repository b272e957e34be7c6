"""The ``stereo`` input: a rectified pair with calibration, from files or a bundled sample."""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field

from dagpipe import Config, stage
from dagpipe.errors import InputError

from ._config import InputFile
from ._stereo_io import CALIBRATION_KEYS, check_calibration, check_pair, read_calibration, read_image
from .types import Calibration, GroundTruth, StereoPair


class StereoConfig(Config):
    sample: Literal["motorcycle"] | None = Field(
        None, description="a bundled sample instead of files: 'motorcycle' (Middlebury 2014, from scikit-image)"
    )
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
    from ._motorcycle import read_motorcycle

    sample = read_motorcycle()
    calib = Calibration(**sample["calibration"])
    disparity = sample["gt_disparity"]
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = (calib.fx * calib.baseline_mm / (disparity + calib.doffs)).astype(np.float32)
    h, w = disparity.shape
    truth = GroundTruth(depth, disparity, np.zeros((0, h, w), dtype=bool), [])
    return StereoPair(sample["left"], sample["right"], calib, "motorcycle"), truth


@stage("stereo", outputs={"pair": StereoPair, "truth": GroundTruth | None})
def stereo(config: StereoConfig) -> dict[str, object]:
    """A rectified stereo pair with calibration (fx, fy, cx, cy, baseline_mm, doffs).

    From ``left``/``right`` image files plus a ``calibration`` file or the
    calibration fields, or from a bundled ``sample``. The ``truth`` output
    carries ground truth where the sample has it (None for user files).
    """
    if config.sample == "motorcycle":
        pair, truth = _motorcycle()
        return {"pair": pair, "truth": truth}
    if not config.left or not config.right:
        missing = "left" if not config.left else "right"
        raise InputError("give both 'left' and 'right' image files, or a 'sample'", field=missing)
    left = read_image(config.left, field="left", allow_gray=config.allow_gray)
    right = read_image(config.right, field="right", allow_gray=config.allow_gray)
    check_pair(left, right, left_file=config.left, right_file=config.right)
    return {"pair": StereoPair(left, right, _calibration(config), config.left), "truth": None}
