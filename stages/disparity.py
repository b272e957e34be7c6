"""The ``disparity`` node's backends: OpenCV SGBM (any machine) and DEFOM-Stereo (torch)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from dagpipe import Config, stage
from dagpipe.errors import InputError

from ._config import InputFile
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


DEFOM_CHECKPOINTS = (
    "defomstereo_vits_sceneflow.pth",
    "defomstereo_vitl_sceneflow.pth",
    "defomstereo_vitl_kitti.pth",
    "defomstereo_vitl_middlebury.pth",
    "defomstereo_vitl_eth3d.pth",
    "defomstereo_vits_rvc.pth",
)

_PRECISION = {"fp32": "float32", "fp16": "float16", "bf16": "bfloat16"}


class DefomConfig(Config):
    checkpoint: InputFile = Field(
        None, description="official DEFOM-Stereo weights (.pth, loaded with weights_only=True, or .safetensors)"
    )
    encoder: Literal["vits", "vitb", "vitl"] = Field("vitl", description="DINOv2 size the checkpoint was trained with")
    iters: int = Field(32, ge=1, le=256, description="refinement iterations")
    scale_iters: int = Field(8, ge=0, le=256, description="of which the first are scale updates")
    device: Literal["auto", "cpu", "cuda"] = Field("auto", description="auto: cuda when available")
    precision: Literal["fp32", "fp16", "bf16"] = Field("fp32", description="fp16/bf16 autocast needs a GPU")
    max_size: int | None = Field(None, ge=32, description="shrink so the longer side is at most this (disparity rescaled)")


_MODELS: dict[tuple[str, int, int, str, str], object] = {}


def _defom_model(config: DefomConfig, device: str):
    """Build and load the network once per checkpoint file and device in this process."""
    import os

    from .defom.model import build_defom
    from .defom.weights import load_checkpoint, load_into

    stat = os.stat(config.checkpoint)
    ident = (os.path.realpath(config.checkpoint), stat.st_size, stat.st_mtime_ns, config.encoder, device)
    if ident not in _MODELS:
        try:
            state = load_checkpoint(config.checkpoint)
            model = load_into(build_defom(config.encoder), state).to(device)
        except (ValueError, OSError) as exc:
            raise InputError(
                f"not a DEFOM-Stereo '{config.encoder}' checkpoint: {exc}", field="checkpoint", file=config.checkpoint
            ) from None
        _MODELS.clear()  # one large model at a time
        _MODELS[ident] = model.eval()
    return _MODELS[ident]


@stage("defom", outputs={"disparity": Disparity})
def defom(config: DefomConfig, stereo: StereoPair) -> Disparity:
    """DEFOM-Stereo (Jiang et al. 2025): Depth Anything V2 + RAFT-style iterative stereo.

    Runs the official checkpoints (the paper: ViT-L, 32 iterations, 8 scale
    iterations); padding to a multiple of 32 and unpadding happen inside
    the model, any image size works; NaN where the disparity is not positive.
    torch is imported only when this stage runs.
    """
    if not config.checkpoint:
        raise InputError(
            "DEFOM-Stereo needs its weights: set 'checkpoint' to one of the official files "
            f"({', '.join(DEFOM_CHECKPOINTS)}); graphs that run without weights use the 'sgbm' stage",
            field="checkpoint",
        )
    import torch

    from .defom.model import defom_disparity

    device = ("cuda" if torch.cuda.is_available() else "cpu") if config.device == "auto" else config.device
    if device == "cuda" and not torch.cuda.is_available():
        raise InputError("device is 'cuda' but torch sees no GPU here; use 'auto' or 'cpu'", field="device")
    if device == "cpu" and config.precision != "fp32":
        raise InputError(f"precision '{config.precision}' needs a GPU; use 'fp32' on the CPU", field="precision")
    model = _defom_model(config, device)
    with torch.inference_mode():
        values = defom_disparity(
            model,
            stereo.left,
            stereo.right,
            iters=config.iters,
            scale_iters=config.scale_iters,
            device=device,
            precision=_PRECISION[config.precision],
            max_size=config.max_size,
        )
    return Disparity(values)
