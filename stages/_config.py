"""Config field types shared by the stage modules."""

from __future__ import annotations

import os
from typing import Annotated, Literal

from pydantic import AfterValidator, Field

from dagpipe import FileRef, Scaled
from dagpipe.errors import InputError


def _odd(value: int) -> int:
    if value % 2 != 1:
        raise ValueError(f"must be an odd window side (3, 5, 7, ...), got {value}")
    return value


OddWindow = Annotated[int, Field(ge=1, le=101), AfterValidator(_odd)]
"""Side of a square window centred on a pixel."""

# Pixel fields are given in pixels of the reference frame a source declares (``reference_width``, the
# paper's 1920-px ZED Mini frames by default) and converted to the frame's own by dagpipe.model.units: a value
# written with its unit, ``8px``, is the frame's own pixels. Each kind says how it rounds.

PX_WINDOW = Scaled("px", rounding="odd", minimum=3)
"""A window side: converted to the nearest odd side, at least 3 (the smallest window with neighbours)."""

PX_RADIUS = Scaled("px", rounding="int", minimum=1)
"""A radius or distance in whole pixels (of a structuring element, a window 2r + 1 px across, a
distance-transform threshold): converted to the nearest whole pixel, halves up (r_e = 15 is 8 at half size),
at least 1 when positive (0 stays 0); also each value of a list."""

PX_LENGTH = Scaled("px")
"""A length (a bandwidth, a width): converted without rounding."""

PX_AREA = Scaled("px", power=2, rounding="int", minimum=1)
"""A count of pixels (an area): converted by the square of the scale, to the nearest whole pixel, at least 1."""

PixelWindow = Annotated[int, Field(ge=1, le=101), AfterValidator(_odd), PX_WINDOW]
"""Side of a square window centred on a pixel, in reference pixels (:data:`PX_WINDOW`)."""

PixelRadius = Annotated[int, PX_RADIUS]
PixelLength = Annotated[float, PX_LENGTH]
PixelArea = Annotated[int, PX_AREA]

REFERENCE_WIDTH = 1920
"""The width of the frames the paper's pixel parameters are given for: its ZED Mini's 1920x1080."""

ReferenceWidth = Field(
    REFERENCE_WIDTH,
    ge=16,
    le=100_000,
    description="the frame width (px) the graph's pixel fields are given for (the paper's 1920-px ZED Mini frames): "
    "r_e, r_c, windows, radii, sigma_s... scale by this frame's width / reference_width; null: they are this "
    "frame's own pixels",
)


def pixel_scales(width: int | None, reference_width: int | None) -> dict[str, float] | None:
    """A source's ``unit_scales()``: this frame's pixels per reference pixel (None: the width is not known yet)."""
    if reference_width is None:
        return {"px": 1.0}
    if width is None:
        return None
    return {"px": width / reference_width}


InputFile = Annotated[str | None, FileRef()]
"""A path whose content is part of the cache key; relative to the graph file."""

FrameFile = Annotated[str | None, FileRef(per_frame=True)]
"""An :data:`InputFile` that belongs to one frame: in a dataset, ``{frame}`` in it names each frame's file."""

Fraction = Annotated[float, Field(ge=0.0, le=1.0)]

TorchDevice = Annotated[Literal["auto", "cpu", "cuda"], Field(description="auto: cuda when available")]
"""Where a torch model runs."""


def torch_device(choice: str, *, instead: str = "'auto' or 'cpu'") -> str:
    """The torch device a :data:`TorchDevice` choice names here; refuses 'cuda' on a machine without a GPU,
    naming the choices to use ``instead``."""
    import torch  # lazy, for start-up: torch

    device = ("cuda" if torch.cuda.is_available() else "cpu") if choice == "auto" else choice
    if device == "cuda" and not torch.cuda.is_available():
        raise InputError(f"device is 'cuda' but torch sees no GPU here; use {instead}", field="device")
    return device


KernelDevice = Annotated[
    Literal["cpu", "cuda"],
    Field(
        description="where the stage's kernels run: cpu (compiled) or cuda (torch on the GPU the models use); the same "
        "values to the bit on either (a change still runs the stage again: its key holds every field)"
    ),
]
"""Where a stage with torch twins of its compiled kernels runs them."""


def kernel_device(choice: str) -> str | None:
    """The torch device a :data:`KernelDevice` choice names (None: the compiled kernels, no torch); refuses 'cuda'
    on a machine without a GPU."""
    return None if choice == "cpu" else torch_device(choice, instead="'cpu' (the compiled kernels, the same values)")


def path_from_env(variable: str):
    """A default factory: the absolute path in environment ``variable``, or None when it is unset.

    Model weights live outside the project and every graph that uses them
    would otherwise need its own ``--set``; the value still lands in the
    node's config, so run.json and the cache key show which file ran.
    """

    def factory() -> str | None:
        value = os.environ.get(variable, "").strip()
        return os.path.abspath(os.path.expanduser(value)) if value else None

    factory.__name__ = f"from_{variable}"
    return factory
