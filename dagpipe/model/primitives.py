"""Stages: a name, a config model, typed ports and a pure function.

A stage is declared with :func:`stage` on a plain function whose first
parameter is its config and whose other parameters are its input ports,
typed with :class:`~dagpipe.model.data.Data` subclasses (``X | None`` marks an
optional port)::

    @stage("depth", outputs={"depth": Depth})
    def depth(config: DepthConfig, disparity: Disparity, stereo: StereoPair) -> Depth:
        ...

A function with one output returns the value; with several it returns a
mapping from output name to value.
"""

from __future__ import annotations

import inspect
import types
import typing
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Mapping

from pydantic import BaseModel, ConfigDict, ValidationInfo, field_validator

from dagpipe.model.data import Data

__all__ = ["Config", "FileRef", "Port", "Stage", "stage", "file_fields"]


def _numeric(annotation: Any) -> bool:
    """True for ``int``, ``float``, unions of them with other types that are not ``bool``, and lists
    or tuples of such numbers."""
    if annotation in (int, float):
        return True
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin in (list, tuple):
        return bool(args) and all(a is Ellipsis or _numeric(a) for a in args)
    return origin in (typing.Union, types.UnionType) and bool not in args and any(_numeric(a) for a in args)


def _has_boolean(value: Any) -> bool:
    return isinstance(value, bool) or (isinstance(value, (list, tuple)) and any(isinstance(v, bool) for v in value))


class Config(BaseModel):
    """Base of stage configs: unknown fields are errors; values are frozen.

    Numbers are finite (NaN and infinity are refused where a stage would
    reject them only once it runs), and ``true``/``false`` are not numbers:
    pydantic would otherwise read ``--set n=true`` as 1.
    """

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    @field_validator("*", mode="before")
    @classmethod
    def _no_booleans_for_numbers(cls, value: Any, info: ValidationInfo) -> Any:
        if info.field_name is not None and _has_boolean(value) and _numeric(cls.model_fields[info.field_name].annotation):
            raise ValueError(f"a number is expected, got {str(value).lower()}")
        return value


class FileRef:
    """Marks a config field as a path whose *content* is part of the cache key.

    Use as ``Annotated[str | None, FileRef()]``. A relative path in a graph
    file is taken relative to that file; the key uses the content digest in
    place of the path, so moving a file does not re-run anything and editing
    it does. In a dataset graph (see :mod:`dagpipe.model.dataset`) ``{frame}`` in
    the path stands for the frame's name; ``per_frame=True`` marks a file
    that belongs to one frame (masks of its image), which the frames of a
    dataset must not share.
    """

    def __init__(self, *, per_frame: bool = False) -> None:
        self.per_frame = per_frame

    def __repr__(self) -> str:
        return "FileRef(per_frame=True)" if self.per_frame else "FileRef()"


def file_fields(config_type: type[BaseModel], *, per_frame: bool = False) -> list[str]:
    """Names of the config fields marked with :class:`FileRef` (only the per-frame ones with ``per_frame``)."""
    return [
        name
        for name, info in config_type.model_fields.items()
        if any(isinstance(m, FileRef) and (m.per_frame or not per_frame) for m in info.metadata)
    ]


@dataclass(frozen=True, slots=True)
class Port:
    """A stage's input or output. ``pinned``: an input the stage measures against as its producer made it,
    which a node inserted after that producer (``after:``) leaves wired there."""

    name: str
    type: type[Data]
    optional: bool = False
    pinned: bool = False

    @property
    def type_label(self) -> str:
        return self.type.type_name + (" | None" if self.optional else "")


@dataclass(frozen=True)
class Stage:
    """A registered stage. ``fn(config, **inputs)`` does the work."""

    name: str
    fn: Callable[..., Any]
    config: type[Config]
    inputs: Mapping[str, Port]
    outputs: Mapping[str, Port]
    version: str | None = None
    doc: str = ""
    module: str = field(default="")
    measures: bool = False  # its config is how a result is judged (a metric, a score), not how it is made

    def __call__(self, config: Config, **inputs: Any) -> dict[str, Any]:
        result = self.fn(config, **inputs)
        if len(self.outputs) == 1 and not (isinstance(result, Mapping) and result.keys() == self.outputs.keys()):
            result = {next(iter(self.outputs)): result}
        if not isinstance(result, Mapping) or set(result) != set(self.outputs):
            got = sorted(result) if isinstance(result, Mapping) else type(result).__name__
            raise TypeError(f"stage '{self.name}' must return the outputs {sorted(self.outputs)}, got {got}")
        for name, port in self.outputs.items():
            value = result[name]
            if value is None and port.optional:
                continue
            if not isinstance(value, port.type):
                raise TypeError(f"stage '{self.name}' output '{name}' must be {port.type_label}, got {type(value).__name__}")
        return dict(result)

    @property
    def summary(self) -> str:
        return self.doc.strip().splitlines()[0] if self.doc.strip() else ""


def _port_type(annotation: Any, where: str) -> tuple[type[Data], bool]:
    optional = False
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        optional = len(args) < len(typing.get_args(annotation))
        if len(args) == 1:
            annotation = args[0]
    if isinstance(annotation, type) and issubclass(annotation, Data):
        return annotation, optional
    raise TypeError(f"{where} must be annotated with a dagpipe Data type (or 'Type | None' for an optional port), got {annotation!r}")


_REGISTRY: dict[str, Stage] = {}


def stage(
    name: str,
    *,
    outputs: Mapping[str, Any] | None = None,
    version: str | None = None,
    pinned: Iterable[str] = (),
    measures: bool = False,
) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """Register ``fn`` as the stage ``name`` and return ``fn`` unchanged.

    ``outputs`` maps output names to types; without it the return
    annotation gives a single output called ``out``. ``version`` is a salt
    for the cache key, for changes the code fingerprint cannot see.
    ``pinned`` names the inputs the stage measures against as their
    producer made them (:attr:`Port.pinned`): a variant that inserts a
    filter after that producer filters the other consumers' data, not these.
    ``measures``: the stage judges a result (a metric, a score), so its
    config is the ruler, which a tuning must not search.
    """
    pinned = frozenset(pinned)

    def register(fn: Callable[..., Any]) -> Callable[..., Any]:
        where = f"stage '{name}' ({fn.__module__}.{fn.__qualname__})"
        hints = typing.get_type_hints(fn)
        params = list(inspect.signature(fn).parameters.values())
        if not params:
            raise TypeError(f"{where}: the first parameter must be the config")
        config_type = hints.get(params[0].name)
        if not (isinstance(config_type, type) and issubclass(config_type, Config)):
            raise TypeError(f"{where}: annotate the first parameter with a dagpipe Config subclass")
        inputs: dict[str, Port] = {}
        for param in params[1:]:
            if param.name not in hints:
                raise TypeError(f"{where}: input '{param.name}' has no type annotation; add ': SomeDataType'")
            port_type, optional = _port_type(hints[param.name], f"{where} input '{param.name}'")
            inputs[param.name] = Port(param.name, port_type, optional or param.default is None, param.name in pinned)
        if pinned - inputs.keys():
            raise TypeError(f"{where}: pinned names no input of it: {sorted(pinned - inputs.keys())}")
        declared = outputs if outputs is not None else {"out": hints.get("return")}
        out_ports = {}
        for out_name, annotation in declared.items():
            port_type, optional = _port_type(annotation, f"{where} output '{out_name}'")
            out_ports[out_name] = Port(out_name, port_type, optional)
        registered = Stage(
            name=name,
            fn=fn,
            config=config_type,
            inputs=inputs,
            outputs=out_ports,
            version=version,
            doc=inspect.getdoc(fn) or "",
            module=fn.__module__,
            measures=measures,
        )
        existing = _REGISTRY.get(name)
        if existing is not None and (existing.module, existing.fn.__qualname__) != (fn.__module__, fn.__qualname__):
            raise TypeError(f"{where}: the name is already registered by {existing.module}")
        _REGISTRY[name] = registered
        return fn

    return register


def registered_stages() -> Mapping[str, Stage]:
    return _REGISTRY
