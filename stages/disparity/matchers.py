"""The ``disparity`` node's backends: OpenCV SGBM (any machine) and DEFOM-Stereo (torch).

Both warn (the warnings are kept with the cached result and repeated when
it is reused) when the disparity map looks wrong for the scene: a search
range the scene does not fit, or too few matched pixels.
"""

from __future__ import annotations

import logging
import math
import os
import stat
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, field_validator, model_validator

from dagpipe import Config, stage
from dagpipe.errors import InputError
from stages._config import InputFile, TorchDevice, path_from_env, torch_device
from stages._files import check_readable_file
from stages.disparity._sgbm import disparity_warnings, highest_disparity, searched_range, sgbm_disparity
from stages.types import Disparity, StereoPair

log = logging.getLogger(__name__)


_C_INT = 2**31 - 1  # OpenCV takes these as C ints


class SgbmConfig(Config):
    min_disparity: int = Field(0, ge=-1024, le=1024, description="smallest disparity searched (px)")
    num_disparities: int | Literal["auto"] = Field(
        "auto",
        description="width of the search range (px, a multiple of 16), or 'auto': up to the largest disparity the "
        "source expects (its nearest depth)",
    )
    block_size: int = Field(5, ge=1, le=51, description="odd matching window side (px)")
    mode: Literal["sgbm", "hh", "sgbm_3way", "hh4"] = Field("sgbm_3way", description="OpenCV SGBM variant")
    p1: int | None = Field(None, ge=0, le=_C_INT, description="penalty for disparity changes of 1 (default 8*c*b^2)")
    p2: int | None = Field(None, ge=0, le=_C_INT, description="penalty for larger changes (default 32*c*b^2)")
    disp12_max_diff: int = Field(1, ge=-1, le=4096, description="left-right check tolerance (px); <= 0 disables")
    pre_filter_cap: int = Field(63, ge=1, le=63)
    uniqueness_ratio: int = Field(10, ge=0, le=100, description="margin (%) the best cost must win by")
    speckle_window_size: int = Field(100, ge=0, le=100_000_000, description="largest speckle region invalidated (px); 0 disables")
    speckle_range: int = Field(2, ge=0, le=4096, description="disparity variation within a speckle region")
    downscale: Literal[1, 2, 4] = Field(1, description="match at 1/downscale resolution, disparity rescaled")

    @model_validator(mode="after")
    def _check(self) -> "SgbmConfig":
        if self.block_size % 2 != 1:
            raise ValueError(f"block_size must be odd, got {self.block_size}")
        if self.num_disparities != "auto" and not (16 <= self.num_disparities <= 2048 and self.num_disparities % 16 == 0):
            raise ValueError(f"num_disparities must be 'auto' or a multiple of 16 in [16, 2048], got {self.num_disparities}")
        if self.p1 is not None and self.p2 is not None and self.p1 >= self.p2:
            raise ValueError(f"p1 must be smaller than p2, got p1={self.p1}, p2={self.p2}")
        if self.p1 is not None and self.p2 is None and self.p1 >= 32 * self.block_size**2:
            # the default p2 is 32*c*b^2: for a grey image (c = 1) it would not exceed this p1
            raise ValueError(f"p1={self.p1} is not below the default p2 (32*c*block_size^2); set p2 above p1 too")
        return self


def search_width(config: SgbmConfig, stereo: StereoPair) -> int:
    """``num_disparities``, or for 'auto' the multiple of 16 that reaches the source's largest disparity.

    .. math:: n_d = 16 \\left\\lceil \\frac{\\max(d_{max} + 1 - d_{min}, 16)}{16} \\right\\rceil
    """
    if config.num_disparities != "auto":
        return config.num_disparities
    if stereo.max_disparity is None:
        raise InputError("the stereo source gives no disparity bound: set num_disparities", field="num_disparities")
    return 16 * math.ceil(max(stereo.max_disparity + 1 - config.min_disparity, 16) / 16)


@stage("sgbm", outputs={"disparity": Disparity})
def sgbm(config: SgbmConfig, stereo: StereoPair) -> Disparity:
    """Semi-global block matching (OpenCV StereoSGBM, Hirschmuller 2008); invalid = NaN.

    The search covers ``[min_disparity, min_disparity + num_disparities)``;
    with ``num_disparities: auto`` it reaches the largest disparity the
    source expects (:attr:`StereoPair.max_disparity`, from its nearest
    depth). At 1/``downscale`` resolution OpenCV searches whole sixteens of
    candidates, which can reach beyond that end: what it finds there is
    kept, and the output's ``search`` ends at the top of what the matcher
    searched (:func:`stages.disparity._sgbm.searched_range`), where a scene
    nearer than the search piles when it piles. Warns when many matches
    sit at the top of the range, when the unmatched left band is wide, or
    when few pixels match.
    """
    width = search_width(config, stereo)
    values = sgbm_disparity(stereo.left, stereo.right, **{**config.model_dump(), "num_disparities": width})
    search = searched_range(config.min_disparity, width, config.downscale)
    highest = highest_disparity(config.min_disparity, width, config.downscale)
    for message in disparity_warnings(values, search=search, highest=highest, left=stereo.left, right=stereo.right):
        log.warning("%s", message)
    return Disparity(values, (float(config.min_disparity), highest))


DEFOM_CHECKPOINTS = (
    "defomstereo_vits_sceneflow.pth",
    "defomstereo_vitl_sceneflow.pth",
    "defomstereo_vitl_kitti.pth",
    "defomstereo_vitl_middlebury.pth",
    "defomstereo_vitl_eth3d.pth",
    "defomstereo_vits_rvc.pth",
)

DEFOM_CHECKPOINT_ENV = "DAGPIPE_DEFOM_CHECKPOINT"

_PRECISION: dict[str, Literal["float32", "float16", "bfloat16"]] = {"fp32": "float32", "fp16": "float16", "bf16": "bfloat16"}


class DefomConfig(Config):
    checkpoint: InputFile = Field(
        default_factory=path_from_env(DEFOM_CHECKPOINT_ENV),
        description=f"official DEFOM-Stereo weights (.pth, loaded with weights_only=True, or .safetensors); "
        f"default: ${DEFOM_CHECKPOINT_ENV}",
    )
    encoder: Literal["vits", "vitb", "vitl"] = Field("vitl", description="DINOv2 size the checkpoint was trained with")
    iters: int = Field(32, ge=1, le=256, description="refinement iterations")
    scale_iters: int = Field(8, ge=0, le=256, description="of which the first are scale updates")
    device: TorchDevice = "auto"
    precision: Literal["fp32", "fp16", "bf16"] = Field("fp32", description="fp16/bf16 autocast needs a GPU")
    max_size: int | None = Field(None, ge=32, description="shrink so the longer side is at most this (disparity rescaled)")

    @field_validator("checkpoint")
    @classmethod
    def _checkpoint_format(cls, value: str | None) -> str | None:
        # from a few bytes, before the run hashes the file (a mistaken 100 GB file would take a minute)
        problem = checkpoint_format_problem(value) if value else None
        if problem:
            raise ValueError(problem)
        return value


def checkpoint_format_problem(path: str) -> str | None:
    """Why the file at ``path`` is no checkpoint, from its first bytes (None: it may be one, or is not there).

    A ``.pth``/``.pt`` is torch's zip archive (``PK``) or an old pickle (protocol 2 to 5, ``0x80``); a
    ``.safetensors`` starts with its JSON header's length (8 bytes, little-endian, less than the file)
    and the header's ``{``.
    """
    try:
        info = os.stat(path)
    except (OSError, ValueError):
        return None  # missing or unreadable: the run says so, naming the field
    if not stat.S_ISREG(info.st_mode):
        return None
    suffix = Path(path).suffix.lower()
    with open(path, "rb") as stream:
        head = stream.read(9)
    if suffix in (".pth", ".pt"):
        if head[:2] == b"PK" or (len(head) >= 2 and head[0] == 0x80 and 2 <= head[1] <= 5):
            return None
        return f"{path} is not a torch checkpoint (neither torch.save's zip archive nor a pickle): its first bytes are {head[:8]!r}"
    if suffix == ".safetensors":
        if len(head) == 9 and 0 < int.from_bytes(head[:8], "little") < info.st_size and head[8:9] == b"{":
            return None
        return f"{path} is not a safetensors file (no header length and JSON header at its start)"
    return f"a checkpoint ends in .pth, .pt or .safetensors, got {path}"


_MODELS: dict[tuple[str, int, int, str, str], Any] = {}


def _defom_model(config: DefomConfig, device: str):
    """Build and load the network once per checkpoint file and device in this process."""
    from stages.disparity._defom.model import build_defom  # lazy, for start-up: torch
    from stages.disparity._defom.weights import load_checkpoint, load_into

    checkpoint: str = config.checkpoint  # type: ignore[assignment]  # defom_disparity refuses a missing one first
    check_readable_file(Path(checkpoint), field="checkpoint", what="checkpoint")
    info = os.stat(checkpoint)
    ident = (os.path.realpath(checkpoint), info.st_size, info.st_mtime_ns, config.encoder, device)
    if ident not in _MODELS:
        try:
            state = load_checkpoint(checkpoint)
            model = load_into(build_defom(config.encoder), state).to(device)
        except (ValueError, OSError) as exc:
            raise InputError(f"not a DEFOM-Stereo '{config.encoder}' checkpoint: {exc}", field="checkpoint", file=checkpoint) from None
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
            f"({', '.join(DEFOM_CHECKPOINTS)}), or export {DEFOM_CHECKPOINT_ENV}=PATH for every graph; "
            "graphs that run without weights use the 'sgbm' stage",
            field="checkpoint",
        )
    import torch  # lazy, for start-up: torch

    from stages.disparity._defom.model import defom_disparity

    device = torch_device(config.device)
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
    for message in disparity_warnings(values, left=stereo.left, right=stereo.right):
        log.warning("%s", message)
    return Disparity(values)
