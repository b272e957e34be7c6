"""Graphs as written, before they are built: nodes with their stage names, configs and wiring as
the files give them, references to outputs, and the names those may use."""

from __future__ import annotations

import copy
import difflib
import re
from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping

from dagpipe.model.primitives import Stage

__all__ = ["NODE_ID", "RawGraph", "RawNode", "Ref", "did_you_mean", "good_name", "outputs_of_type", "parse_ref", "resolve_output"]

NODE_ID = re.compile(r"^[A-Za-z_][A-Za-z0-9_]{0,63}$")  # ids name files: short and safe


def did_you_mean(name: str, choices: Iterable[str]) -> str:
    close = difflib.get_close_matches(name, list(choices), n=1, cutoff=0.6)
    return f" (did you mean '{close[0]}'?)" if close else ""


@dataclass(frozen=True, slots=True)
class Ref:
    """An edge's source: output ``output`` of node ``node``."""

    node: str
    output: str | None = None

    def __str__(self) -> str:
        return self.node if self.output is None else f"{self.node}.{self.output}"


def parse_ref(text: Any) -> Ref | None:
    if not isinstance(text, str):
        return None
    parts = text.split(".")
    if len(parts) == 1 and NODE_ID.match(parts[0]):
        return Ref(parts[0])
    if len(parts) == 2 and all(NODE_ID.match(p) for p in parts):
        return Ref(parts[0], parts[1])
    return None


@dataclass
class RawNode:
    """A node as written: stage name, config dict, wiring, and where it came from."""

    id: str
    stage: str | None
    config: dict[str, Any] = field(default_factory=dict)
    inputs: dict[str, str] = field(default_factory=dict)
    file: str | None = None
    config_files: dict[str, str] = field(default_factory=dict)
    stage_file: str | None = None  # the file (or --stage) that chose the stage, when not ``file``
    previous: dict[str, str] = field(default_factory=dict)  # port -> 'node' or 'node.output' of the previous frame

    def copy(self) -> "RawNode":
        return copy.deepcopy(self)


@dataclass
class RawGraph:
    name: str
    file: str | None = None
    description: str = ""
    nodes: dict[str, RawNode] = field(default_factory=dict)
    outputs: list[str] | None = None
    metrics: str | None = None  # the node whose output summarises a run; None: the node called "metrics"

    def copy(self) -> "RawGraph":
        return copy.deepcopy(self)


def outputs_of_type(stages: Mapping[str, Stage], wanted: type, exclude: Iterable[str] = ()) -> list[str]:
    """Every ``node`` (or ``node.output`` of a node with several) whose output is a ``wanted``, in node order."""
    excluded = set(exclude)
    return [
        node_id if len(stage.outputs) == 1 else f"{node_id}.{name}"
        for node_id, stage in stages.items()
        if node_id not in excluded
        for name, port in stage.outputs.items()
        if issubclass(port.type, wanted)
    ]


def resolve_output(ref: Ref, stage: Stage) -> str | None:
    """The output name ``ref`` means on ``stage`` (None when it does not exist)."""
    if ref.output is None:
        return next(iter(stage.outputs)) if len(stage.outputs) == 1 else None
    return ref.output if ref.output in stage.outputs else None


def good_name(name: Any) -> bool:
    return (
        isinstance(name, (str, int))
        and 0 < len(str(name)) <= 100
        and not {"/", "\\", "\0"} & set(str(name))
        and str(name) not in (".", "..")
    )
