"""A depth clamp: branch depth beyond a working range is invalid.

A UAV pruning arm reaches so far; depth beyond ``max_mm`` (or nearer than
``min_mm``) belongs to the background or to a disparity error, not to a
branch the arm can cut.
"""

from __future__ import annotations

import numpy as np
from pydantic import Field, model_validator

from dagpipe import Config, stage
from stages.types import BranchDepths


class ClampConfig(Config):
    min_mm: float = Field(0.0, ge=0.0, description="depth nearer than this is invalid (mm)")
    max_mm: float = Field(3000.0, gt=0.0, description="depth beyond this is invalid (mm)")

    @model_validator(mode="after")
    def _ordered(self) -> "ClampConfig":
        if self.min_mm >= self.max_mm:
            raise ValueError(f"min_mm ({self.min_mm}) must be below max_mm ({self.max_mm})")
        return self


@stage("clamp_depth", outputs={"branch_depths": BranchDepths})
def clamp_depth(config: ClampConfig, branch_depths: BranchDepths) -> BranchDepths:
    """Set to NaN every branch pixel whose depth Z is outside [min_mm, max_mm]."""
    clamped = []
    for depth in branch_depths.depths:
        with np.errstate(invalid="ignore"):
            outside = (depth < config.min_mm) | (depth > config.max_mm)
        clamped.append(np.where(outside, np.float32(np.nan), depth).astype(np.float32, copy=False))
    return branch_depths.with_depths(clamped)
