"""matplotlib, imported on first use with the file-only Agg backend."""

from __future__ import annotations

import io
from types import ModuleType
from typing import Any


def pyplot() -> ModuleType:
    import matplotlib  # lazy, for start-up: matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # lazy, for start-up: matplotlib

    return plt


def png_bytes(figure: Any, dpi: int = 100) -> bytes:
    """The figure as PNG, without the Software metadata (so bytes depend on the drawing only); closes it."""
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=dpi, metadata={"Software": None})
    pyplot().close(figure)
    return buffer.getvalue()
