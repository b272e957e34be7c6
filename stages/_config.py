"""Config field types shared by the stage modules."""

from __future__ import annotations

from typing import Annotated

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
