"""The ``disparity`` node's backends: OpenCV SGBM (any machine)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from dagpipe import Config, stage

from ._stereo_io import sgbm_disparity
from .types import Disparity, StereoPair


class SgbmConfig(Config):
    min_disparity: int = Field(0, ge=-1024, le=1024, description="smallest disparity searched (px)")
    num_disparities: int = Field(128, ge=16, le=2048, multiple_of=16, description="width of the search range (px)")
    block_size: int = Field(5, ge=1, le=51, description="odd matching window side (px)")
    mode: Literal["sgbm", "hh", "sgbm_3way", "hh4"] = Field("sgbm_3way", description="OpenCV SGBM variant")
    p1: int | None = Field(None, ge=0, description="penalty for disparity changes of 1 (default 8*c*b^2)")
    p2: int | None = Field(None, ge=0, description="penalty for larger changes (default 32*c*b^2)")
    disp12_max_diff: int = Field(1, description="left-right check tolerance (px); <= 0 disables")
    pre_filter_cap: int = Field(63, ge=1, le=63)
    uniqueness_ratio: int = Field(10, ge=0, le=100, description="margin (%) the best cost must win by")
    speckle_window_size: int = Field(100, ge=0, description="largest speckle region invalidated; 0 disables")
    speckle_range: int = Field(2, ge=0, description="disparity variation within a speckle region")
    downscale: Literal[1, 2, 4] = Field(1, description="match at 1/downscale resolution, disparity rescaled")

    @model_validator(mode="after")
    def _check(self) -> "SgbmConfig":
        if self.block_size % 2 != 1:
            raise ValueError(f"block_size must be odd, got {self.block_size}")
        if self.p1 is not None and self.p2 is not None and self.p1 >= self.p2:
            raise ValueError(f"p1 must be smaller than p2, got p1={self.p1}, p2={self.p2}")
        return self


@stage("sgbm", outputs={"disparity": Disparity})
def sgbm(config: SgbmConfig, stereo: StereoPair) -> Disparity:
    """Semi-global block matching (OpenCV StereoSGBM, Hirschmuller 2008); invalid = NaN."""
    values = sgbm_disparity(stereo.left, stereo.right, **config.model_dump())
    return Disparity(values)
