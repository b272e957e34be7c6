"""Typed values that flow between stages.

A data type is a frozen dataclass deriving from :class:`Data` whose fields
hold numpy arrays, lists or tuples of arrays, nested :class:`Data`, or plain
JSON values. That is all dagpipe needs to hash a value, store it in zarr and
read it back: :func:`encode` splits a value into named arrays plus a JSON
*layout* that says how to rebuild it, and :func:`decode` rebuilds it.

Stage packages define their own types on top of this (a stereo pair, a mask
set, ...); dagpipe itself knows none of them.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any, ClassVar, Mapping

import numpy as np

from dagpipe._plotting import png_bytes

__all__ = ["Data", "Figures", "data_type", "encode", "decode", "registered_types"]

_TYPES: dict[str, type["Data"]] = {}

Layout = dict[str, Any]


class Data:
    """Base of every value type that stages exchange.

    Subclasses are ``@dataclasses.dataclass(frozen=True, eq=False)``. A
    subclass that is naturally one array names it in ``array_field`` so that
    ``numpy.asarray(value)`` works. ``export`` writes the value for people to
    use (the runner calls it for a graph's final outputs); the default writes
    an ``.npz`` of the arrays and a ``.json`` of the rest. ``summary`` is the
    JSON a run reports for the value (None by default).
    """

    type_name: ClassVar[str]
    array_field: ClassVar[str | None] = None

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        name = cls.__dict__.get("type_name", cls.__name__)
        cls.type_name = name
        previous = _TYPES.get(name)
        if previous is not None and previous.__qualname__ != cls.__qualname__:
            raise TypeError(f"data type name {name!r} is already used by {previous!r}")
        _TYPES[name] = cls

    def __array__(self, dtype: Any = None, copy: bool | None = None) -> np.ndarray:
        if self.array_field is None:
            raise TypeError(f"{type(self).__name__} is not array-like")
        value = np.asarray(getattr(self, self.array_field), dtype=dtype)
        return value.copy() if copy else value

    def export(self, directory: Path, name: str) -> list[Path]:
        """Write this value as ``directory/name.*`` files; return their paths."""
        arrays, layout = encode(self)
        written = []
        if arrays:
            path = directory / f"{name}.npz"
            np.savez_compressed(path, allow_pickle=False, **arrays)
            written.append(path)
        path = directory / f"{name}.json"
        path.write_text(json.dumps(layout, indent=1, allow_nan=True))
        written.append(path)
        return written

    def summary(self) -> Any:
        return None


@dataclasses.dataclass(frozen=True, eq=False)
class Figures(Data):
    """Named figures as PNG files: ``png[i]`` holds the encoded bytes of ``names[i]``.

    Stored encoded (a few hundred kB each) rather than as pixels, and
    exported as ``<output>_<name>.png``; interactive figures (plotly JSON)
    as ``<output>_<view>.plotly.json``. ``dagpipe report`` shows the figures
    of every run it finds.
    """

    names: tuple[str, ...]
    png: tuple[np.ndarray, ...]  # (n,) uint8 each
    views: tuple[str, ...] = ()  # interactive figures: names ...
    plotly: tuple[str, ...] = ()  # ... and their plotly figure JSON

    @classmethod
    def from_png(cls, figures: Mapping[str, bytes], views: Mapping[str, Any] | None = None) -> "Figures":
        """Figures from their PNG bytes, keeping their order; ``views`` are plotly figures or their JSON."""
        views = views or {}
        return cls(
            tuple(figures),
            tuple(np.frombuffer(png, dtype=np.uint8).copy() for png in figures.values()),
            tuple(views),
            tuple(v if isinstance(v, str) else v.to_json() for v in views.values()),
        )

    @classmethod
    def from_matplotlib(cls, figures: Mapping[str, Any], dpi: int = 100, views: Mapping[str, Any] | None = None) -> "Figures":
        """Encode (and close) matplotlib figures, keeping their order; ``views`` are plotly figures."""
        return cls.from_png({name: png_bytes(f, dpi) for name, f in figures.items()}, views)

    def __getitem__(self, name: str) -> bytes:
        return self.png[self.names.index(name)].tobytes()

    def export(self, directory: Path, name: str) -> list[Path]:
        written = []
        for figure, data in zip(self.names, self.png):
            path = directory / f"{name}_{figure}.png"
            path.write_bytes(data.tobytes())
            written.append(path)
        for view, spec in zip(self.views, self.plotly):
            path = directory / f"{name}_{view}.plotly.json"
            path.write_text(spec)
            written.append(path)
        return written


def data_type(name: str) -> type[Data]:
    """The registered data type called ``name`` (raises KeyError)."""
    return _TYPES[name]


def registered_types() -> Mapping[str, type[Data]]:
    return dict(_TYPES)


def _json_value(value: Any, where: str) -> Any:
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value)
    if isinstance(value, (list, tuple)):
        return [_json_value(v, where) for v in value]
    if isinstance(value, Mapping):
        return {str(k): _json_value(v, where) for k, v in value.items()}
    raise TypeError(f"{where}: cannot store a value of type {type(value).__name__}")


def _holds_arrays(value: Any) -> bool:
    if isinstance(value, (np.ndarray, Data)):
        return True
    if isinstance(value, (list, tuple)):
        return any(_holds_arrays(v) for v in value)
    if isinstance(value, Mapping):
        return any(_holds_arrays(v) for v in value.values())
    return False


def encode(value: Any, prefix: str = "v") -> tuple[dict[str, np.ndarray], Layout]:
    """Split ``value`` into named arrays and a JSON layout.

    Array names are dotted paths (``v.masks``, ``v.crops.3``); the layout
    refers to them by name, so the pair is enough for :func:`decode`.
    """
    arrays: dict[str, np.ndarray] = {}

    def walk(item: Any, path: str) -> Layout:
        if isinstance(item, np.ndarray):
            if item.dtype.hasobject or item.dtype.fields is not None:
                raise TypeError(f"{path}: arrays of dtype {item.dtype} cannot be stored")
            arrays[path] = item
            return {"array": path}
        if isinstance(item, Data):
            fields = {
                f.name: walk(getattr(item, f.name), f"{path}.{f.name}")
                for f in dataclasses.fields(item)  # type: ignore[arg-type]
            }
            return {"type": item.type_name, "fields": fields}
        if isinstance(item, tuple):
            return {"tuple": [walk(v, f"{path}.{i}") for i, v in enumerate(item)]}
        if isinstance(item, list) and _holds_arrays(item):
            return {"list": [walk(v, f"{path}.{i}") for i, v in enumerate(item)]}
        if isinstance(item, Mapping) and _holds_arrays(item):
            return {"dict": {str(k): walk(v, f"{path}.{k}") for k, v in item.items()}}
        return {"value": _json_value(item, path)}

    layout = walk(value, prefix)
    return arrays, layout


def decode(layout: Layout, arrays: Mapping[str, np.ndarray]) -> Any:
    """Rebuild a value from :func:`encode`'s layout and arrays."""
    if "array" in layout:
        return arrays[layout["array"]]
    if "type" in layout:
        cls = _TYPES[layout["type"]]
        return cls(**{k: decode(v, arrays) for k, v in layout["fields"].items()})
    if "list" in layout:
        return [decode(v, arrays) for v in layout["list"]]
    if "tuple" in layout:
        return tuple(decode(v, arrays) for v in layout["tuple"])
    if "dict" in layout:
        return {k: decode(v, arrays) for k, v in layout["dict"].items()}
    return layout["value"]


def layout_arrays(layout: Layout) -> list[str]:
    """Names of the arrays a layout refers to, in a stable order."""
    names: list[str] = []

    def walk(node: Layout) -> None:
        if "array" in node:
            names.append(node["array"])
        elif "type" in node:
            for child in node["fields"].values():
                walk(child)
        elif "list" in node or "tuple" in node:
            for child in node.get("list") or node.get("tuple") or []:
                walk(child)
        elif "dict" in node:
            for child in node["dict"].values():
                walk(child)

    walk(layout)
    return names
