"""Config fields in a unit the graph converts to its data's own: pixels of a reference frame, say.

A stage marks a numeric config field with :class:`Scaled`::

    radius: Annotated[int, Scaled("px", rounding="int", minimum=1)] = 15

Its value is then given in a *reference* unit, and the node that knows the
data's own size says how many of the data's units one reference unit is:
its config defines ``unit_scales(self)``, returning ``{"px": 0.5}`` (or
None while it cannot tell, e.g. a dataset before its frames are listed).
Every marked field of every node becomes ``value * factor ** power``,
rounded by the field's rule, and that is the value the stage sees, the
cache key holds and ``run.json`` records (beside the value as written). A
value written with its unit, ``"8px"``, is *pinned*: taken in the data's
own unit, as it is. Without a node that gives a unit's factor, values are
taken as they are.

dagpipe knows nothing of what the unit is: the stage package decides (a
source that knows its frame's width against the width its parameters were
chosen for).
"""

from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass
from types import MappingProxyType
from typing import TYPE_CHECKING, Any, Literal, Mapping

from pydantic import BaseModel, ValidationError

from dagpipe.errors import GraphError, InputError, Problem, quote

if TYPE_CHECKING:
    from dagpipe.model.graph import Node

__all__ = ["Scaled", "scaled_fields", "split_pinned", "convert", "resolve_units", "check_resolved", "declared_changes"]

Rounding = Literal["none", "int", "odd"]


@dataclass(frozen=True, slots=True)
class Scaled:
    """Marks a numeric config field (or a list of numbers) as given in a reference ``unit``.

    ``power`` is 1 for a length, 2 for an area (a count of pixels);
    ``rounding`` makes the converted value a float (``none``), the nearest
    integer (``int``) or the nearest odd integer (``odd``, a window side);
    a positive value never converts below ``minimum`` (0 stays 0).
    """

    unit: str
    power: int = 1
    rounding: Rounding = "none"
    minimum: float = 0.0

    def __post_init__(self) -> None:
        if not re.fullmatch(r"[A-Za-z_]+", self.unit):
            raise ValueError(f"a unit is a word of letters, got {self.unit!r}")


def scaled_fields(config_type: type[BaseModel]) -> dict[str, Scaled]:
    """The config fields marked :class:`Scaled`, by name."""
    found = {}
    for name, info in config_type.model_fields.items():
        for meta in info.metadata:
            if isinstance(meta, Scaled):
                found[name] = meta
    return found


_NUMBER = r"[-+]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][-+]?\d+)?"


def _pinned_number(value: Any, unit: str) -> int | float | None:
    """The number of ``"8px"`` (None: ``value`` is not a number written with ``unit``)."""
    if not isinstance(value, str):
        return None
    match = re.fullmatch(rf"\s*({_NUMBER})\s*{re.escape(unit)}\s*", value)
    if match is None:
        return None
    number = float(match.group(1))
    return int(number) if number.is_integer() and not re.search(r"[.eE]", match.group(1)) else number


def split_pinned(config_type: type[BaseModel], values: Mapping[str, Any]) -> tuple[dict[str, Any], frozenset[str]]:
    """``values`` with every pinned value (``"8px"``, or a list of them) turned into its number, and the
    names of those fields. A list that pins some of its numbers and not others is left as it is (its
    validation then fails and says so)."""
    out, pinned = dict(values), set()
    for name, spec in scaled_fields(config_type).items():
        value = values.get(name)
        if isinstance(value, list) and value:
            numbers = [_pinned_number(v, spec.unit) for v in value]
            if all(n is not None for n in numbers):
                out[name] = numbers
                pinned.add(name)
        else:
            number = _pinned_number(value, spec.unit)
            if number is not None:
                out[name] = number
                pinned.add(name)
    return out, frozenset(pinned)


def convert(value: float, factor: float, spec: Scaled) -> float | int:
    """``value`` reference units in the data's own: ``value * factor ** power``, rounded by ``spec``.

    ``int`` rounds half up; ``odd`` takes the nearest odd integer (halfway
    between two, the larger); a positive value never converts below
    ``spec.minimum`` (nor, in :func:`resolve_units`, below the field's own
    ``ge`` bound), or below itself when it is given smaller than that; 0
    stays 0, and a factor of 1 changes nothing.
    """
    if value == 0 or factor == 1:
        return value
    x = value * factor**spec.power
    if spec.rounding == "int":
        x = math.floor(x + 0.5)
    elif spec.rounding == "odd":
        x = 2 * math.floor((x - 1) / 2 + 0.5) + 1
    least = min(spec.minimum, value)
    if value > 0 and x < least:
        x = least
    return int(x) if spec.rounding != "none" else float(x)


def _lower_bound(config_type: type[BaseModel], name: str, spec: Scaled) -> Scaled:
    """``spec`` with its minimum raised to the field's own lower bound (``ge``): a small frame converts a
    count or a radius to the least the field allows, not below it."""
    bounds = [getattr(m, "ge", None) for m in config_type.model_fields[name].metadata]
    floor = max((b for b in bounds if isinstance(b, (int, float))), default=None)
    return spec if floor is None or floor <= spec.minimum else dataclasses.replace(spec, minimum=float(floor))


def _unit_scales(nodes: Mapping[str, "Node"], file: str | None) -> tuple[dict[str, float], list[str], dict[str, str]]:
    """Each unit's factor, the nodes that give units but cannot tell them yet, and each unit's node."""
    factors: dict[str, tuple[float, str]] = {}
    unknown: list[str] = []
    for node in nodes.values():
        hook = getattr(node.config, "unit_scales", None)
        if not callable(hook):
            continue
        try:
            scales = hook()
        except InputError as exc:
            raise node.locate(exc, file) from None
        if scales is None:
            unknown.append(node.id)
            continue
        for unit, factor in scales.items():
            earlier = factors.get(unit)
            if earlier is not None and not math.isclose(earlier[0], factor, rel_tol=1e-12):
                raise GraphError(
                    Problem(
                        f"nodes '{earlier[1]}' and '{node.id}' convert '{unit}' differently ({earlier[0]:g} and {factor:g} of "
                        f"the data's {unit} per reference {unit}): one node of a graph gives a unit's scale",
                        file=file,
                    )
                )
            factors[unit] = (float(factor), node.id)
    return {u: f for u, (f, _) in factors.items()}, unknown, {u: n for u, (_, n) in factors.items()}


def resolve_units(nodes: Mapping[str, "Node"], file: str | None) -> dict[str, "Node"]:
    """``nodes`` with every :class:`Scaled` field converted from the node's declared config.

    A node whose units no node can give yet (a dataset before its frames)
    keeps its declared values and is marked ``unresolved``; it must not run
    (:func:`check_resolved`).
    """
    factors, unknown, providers = _unit_scales(nodes, file)
    resolved = {}
    for node_id, node in nodes.items():
        given = {u: f for u, f in factors.items() if providers[u] == node_id}
        if given != dict(node.provides):
            node = dataclasses.replace(node, provides=MappingProxyType(given))
        declared = node.declared if node.declared is not None else node.config
        fields = scaled_fields(type(declared))
        if not fields:
            resolved[node_id] = node
            continue
        used: dict[str, float] = {}
        changes: dict[str, Any] = {}
        missing = []
        for name, spec in fields.items():
            value = getattr(declared, name)
            if value is None or name in node.pinned:
                continue
            if spec.unit not in factors:
                if unknown:
                    missing.append(name)
                continue
            factor = used[spec.unit] = factors[spec.unit]
            floor = _lower_bound(type(declared), name, spec)
            if isinstance(value, (list, tuple)):
                changes[name] = type(value)(convert(v, factor, floor) for v in value)
            else:
                changes[name] = convert(value, factor, floor)
        unresolved = None
        if missing:
            unresolved = (
                f"node '{unknown[0]}' cannot tell yet how its data's units compare with the reference the fields "
                f"{', '.join(missing)} are given in (a dataset before its frames are listed, or an image whose size "
                "cannot be read); run its frames, or pin the values in the data's own unit"
            )
        config = declared
        if changes and any(changes[k] != getattr(declared, k) for k in changes):
            try:
                config = type(declared).model_validate({**declared.model_dump(), **changes})
            except ValidationError as exc:
                error = exc.errors()[0]
                name = str(error["loc"][0]) if error["loc"] else next(iter(changes))
                marker = fields.get(name)
                unit = marker.unit if marker else "px"
                raise InputError(
                    f"converted to this data's {unit} (x{used.get(unit, 1.0):g}), {getattr(declared, name, None)!r} "
                    f"becomes {quote(changes.get(name))}: {error['msg']}; give a value that converts into range, or pin "
                    f"one in the data's own unit (e.g. '{getattr(declared, name, 0)}{unit}')",
                    field=name,
                    node=node_id,
                    graph=node.source_of(name) or file,
                ) from None
        kept = declared if config is not declared else None
        same = config == node.config and kept == node.declared and used == dict(node.scales) and unresolved == node.unresolved
        resolved[node_id] = (
            node
            if same
            else dataclasses.replace(
                node,
                config=config,
                declared=kept,
                scales=MappingProxyType(used),
                unresolved=unresolved,
            )
        )
    return resolved


def check_resolved(node: "Node", file: str | None) -> None:
    """Raise :class:`InputError` for a node whose unit conversion is not known (see :func:`resolve_units`), or
    for a node that gave the graph's factors and now tells others: its data changed since the graph was built
    (a file rewritten with another size), and the other nodes' fields were converted for the old."""
    if node.unresolved is not None:
        raise InputError(node.unresolved, node=node.id, graph=node.file or file)
    if node.provides:
        hook = getattr(node.config, "unit_scales", None)
        try:
            now = hook() if callable(hook) else None
        except InputError as exc:
            raise node.locate(exc, file) from None
        if now is not None and any(not math.isclose(now.get(u, math.nan), f, rel_tol=1e-12) for u, f in node.provides.items()):
            told = ", ".join(f"{u} x{f:g}" for u, f in node.provides.items())
            raise InputError(
                f"its data changed since the graph was built: the other nodes' fields were converted for {told}, and it "
                f"now gives {', '.join(f'{u} x{f:g}' for u, f in now.items())}; load the graph again",
                node=node.id,
                graph=node.file or file,
            )


def declared_changes(node: "Node") -> dict[str, Any]:
    """The fields a conversion changed, with the values as written (``{}``: none changed)."""
    if node.declared is None:
        return {}
    declared, effective = node.declared.model_dump(mode="json"), node.config_json
    return {k: v for k, v in declared.items() if effective.get(k) != v}
