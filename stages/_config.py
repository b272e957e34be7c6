"""Config field types shared by the stage modules."""

from __future__ import annotations

import os
from typing import Annotated, Literal

from pydantic import AfterValidator, Field

from dagpipe import FileRef


def _odd(value: int) -> int:
    if value % 2 != 1:
        raise ValueError(f"must be an odd window side (3, 5, 7, ...), got {value}")
    return value


OddWindow = Annotated[int, Field(ge=1, le=101), AfterValidator(_odd)]
"""Side of a square window centred on a pixel."""

InputFile = Annotated[str | None, FileRef()]
"""A path whose content is part of the cache key; relative to the graph file."""

FrameFile = Annotated[str | None, FileRef(per_frame=True)]
"""An :data:`InputFile` that belongs to one frame: in a dataset, ``{frame}`` in it names each frame's file."""

Fraction = Annotated[float, Field(ge=0.0, le=1.0)]

TorchDevice = Annotated[Literal["auto", "cpu", "cuda"], Field(description="auto: cuda when available")]
"""Where a torch model runs."""


def torch_device(choice: str) -> str:
    """The torch device a :data:`TorchDevice` choice names here; refuses 'cuda' on a machine without a GPU."""
    import torch

    from dagpipe.errors import InputError

    device = ("cuda" if torch.cuda.is_available() else "cpu") if choice == "auto" else choice
    if device == "cuda" and not torch.cuda.is_available():
        raise InputError("device is 'cuda' but torch sees no GPU here; use 'auto' or 'cpu'", field="device")
    return device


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
