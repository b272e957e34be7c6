"""Parameter checks shared by the maths modules: name the parameter, echo the value."""

from __future__ import annotations

import math
from numbers import Integral, Real
from typing import Any

import numpy as np

from dagpipe.errors import InputError

__all__ = ["check_int", "check_real", "check_mask", "check_image", "check_size"]


def check_int(value: Any, name: str, *, minimum: int | None = None, odd: bool = False) -> int:
    """``value`` as an int (>= ``minimum``, odd if asked), or ValueError naming ``name``.

    Python and numpy integers only: a bool (True as a radius is almost
    surely a mistake) and a float (a window of 5.0) are refused; configs
    hand integers over already.
    """
    ok = isinstance(value, Integral) and not isinstance(value, bool)
    if not ok or (minimum is not None and value < minimum) or (odd and value % 2 == 0):
        kind = "an odd integer" if odd else "an integer"
        bound = f" >= {minimum}" if minimum is not None else ""
        raise ValueError(f"{name} must be {kind}{bound}, got {value!r}")
    return int(value)


def check_real(value: Any, name: str, *, low: float = -math.inf, high: float = math.inf, low_open: bool = False) -> float:
    """``value`` as a finite float in [low, high] (or (low, high]), or ValueError naming ``name``."""
    ok = isinstance(value, Real) and not isinstance(value, bool) and math.isfinite(value)
    if ok:
        ok = (value > low if low_open else value >= low) and value <= high
    if not ok:
        if high == math.inf:
            where = f"{'>' if low_open else '>='} {low}"
        else:
            where = f"in {'(' if low_open else '['}{low}, {high}]"
        raise ValueError(f"{name} must be a finite number {where}, got {value!r}")
    return float(value)


def check_mask(mask: object, name: str = "mask") -> None:
    """ValueError naming ``name`` unless ``mask`` is a 2-D bool ndarray."""
    if not isinstance(mask, np.ndarray) or mask.dtype != np.bool_ or mask.ndim != 2:
        raise ValueError(
            f"{name} must be a 2-D bool ndarray, got "
            f"{type(mask).__name__} dtype={getattr(mask, 'dtype', None)} "
            f"shape={getattr(mask, 'shape', None)}"
        )


def check_image(image: Any, name: str = "image", *, shape: tuple[int, int] | None = None) -> None:
    """ValueError naming ``name`` unless ``image`` is an RGB ``uint8`` ``(H, W, 3)`` ndarray (of ``shape`` (H, W), if given)."""
    ok = isinstance(image, np.ndarray) and image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3
    if not ok or (shape is not None and image.shape[:2] != tuple(shape)):
        size = "" if shape is None else f" of {shape[0]}x{shape[1]} px (H x W)"
        raise ValueError(
            f"{name} must be an RGB uint8 (H, W, 3) ndarray{size}, got {type(image).__name__} "
            f"dtype={getattr(image, 'dtype', None)} shape={getattr(image, 'shape', None)}"
        )


def check_size(shape: tuple[int, ...], expected: tuple[int, ...], *, what: str, against: str, field: str, fix: str = "") -> None:
    """An input error unless the last two axes of ``shape`` (a map's, a stack of masks') are ``expected``'s:
    "``what`` WxH px but ``against`` WxH px``fix``" (``what`` and ``against`` name each side and its verb)."""
    if tuple(shape[-2:]) != tuple(expected[-2:]):
        raise InputError(
            f"{what} {shape[-1]}x{shape[-2]} px but {against} {expected[-1]}x{expected[-2]} px{fix}",
            field=field,
        )
