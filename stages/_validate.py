"""Parameter checks shared by the maths modules: name the parameter, echo the value."""

from __future__ import annotations

import math
from numbers import Integral, Real


def check_int(value: object, name: str, *, minimum: int) -> int:
    """``value`` as an int >= ``minimum``, or ValueError naming ``name``.

    Integral floats (15.0, as YAML or arithmetic may produce) are accepted;
    bools are not, since True as a radius or a seed is almost surely a mistake.
    """
    ok = isinstance(value, Integral) or (isinstance(value, float) and value.is_integer())
    if isinstance(value, bool) or not ok or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def check_real(value: object, name: str, *, low: float, high: float = math.inf, low_open: bool = False) -> float:
    """``value`` as a float in [low, high] (or (low, high]), or ValueError naming ``name``."""
    ok = isinstance(value, Real) and not isinstance(value, bool) and not math.isnan(value)
    if ok:
        ok = (value > low if low_open else value >= low) and value <= high
    if not ok:
        bracket = "(" if low_open else "["
        raise ValueError(f"{name} must lie in {bracket}{low}, {high}], got {value!r}")
    return float(value)
