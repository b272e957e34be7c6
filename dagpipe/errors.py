"""Errors raised by dagpipe, rooted at :class:`DagpipeError`.

Every error carries an ``exit_code``: 2 for problems in what the user gave
(graph files, configs, overrides, input files), 1 for failures while work
runs. The CLI maps them to exit statuses in one place and prints the
message without a traceback.
"""

from __future__ import annotations

import reprlib
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

_QUOTE = reprlib.Repr()
_QUOTE.maxlevel, _QUOTE.maxstring, _QUOTE.maxlong, _QUOTE.maxother = 3, 80, 40, 80
_QUOTE.maxtuple = _QUOTE.maxlist = _QUOTE.maxarray = _QUOTE.maxdict = _QUOTE.maxset = _QUOTE.maxfrozenset = _QUOTE.maxdeque = 6


def quote(value: Any) -> str:
    """``repr(value)`` cut short: a message quotes what was given, never an unbounded expansion of it."""
    return _QUOTE.repr(value)


def shorten(text: str, limit: int = 100) -> str:
    """``text`` as is, or cut short with its length said: a message never repeats an unbounded input."""
    return text if len(text) <= limit else f"{text[: limit - 20]}...({len(text)} characters)"


def _shorten_middle(text: str, limit: int = 160) -> str:
    """A location cut in its middle: the end of a path (the file, the variant) is what tells it apart."""
    if len(text) <= limit:
        return text
    return f"{text[:40]}...({len(text)} characters)...{text[-(limit - 70) :]}"


def _located(message: str, sep: str, head: str | None, **where: str | None) -> str:
    """``message`` prefixed with where it happened: ``file: node 'x': field 'y': ...``."""
    parts = [_shorten_middle(head)] if head else []
    parts += [f"{label} '{shorten(value)}'" for label, value in where.items() if value]
    return f"{sep.join(parts)}: {message}" if parts else message


class DagpipeError(Exception):
    """Base of every error dagpipe raises on purpose."""

    exit_code: int = 1


@dataclass(frozen=True, slots=True)
class Problem:
    """One thing wrong with a graph: where it is and what to do about it."""

    message: str
    file: str | None = None
    node: str | None = None
    field: str | None = None

    def __str__(self) -> str:
        return _located(self.message, ": ", self.file, node=self.node, field=self.field)


class GraphError(DagpipeError, ValueError):
    """A graph file, config or override is invalid; holds every problem found."""

    exit_code = 2

    def __init__(self, problems: Sequence[Problem] | Problem | str) -> None:
        if isinstance(problems, str):
            problems = [Problem(problems)]
        elif isinstance(problems, Problem):
            problems = [problems]
        self.problems: tuple[Problem, ...] = tuple(problems)
        count = len(self.problems)
        head = "1 problem" if count == 1 else f"{count} problems"
        super().__init__(f"{head}:\n" + "\n".join(f"  - {p}" for p in self.problems))


class InputError(DagpipeError, ValueError):
    """Data a stage was given is unusable (a missing file, a size mismatch...).

    Stages raise it with the ``field`` and ``file`` they know of; the runner
    fills in the node id and the graph file before it reaches the user.
    """

    exit_code = 2

    def __init__(
        self,
        message: str,
        *,
        field: str | None = None,
        file: str | None = None,
        node: str | None = None,
        graph: str | None = None,
    ) -> None:
        self.message = message
        self.field = field
        self.file = None if file is None else str(file)
        self.node = node
        self.graph = graph
        super().__init__(self._render())

    def located(self, *, node: str, graph: str | None) -> "InputError":
        return InputError(self.message, field=self.field, file=self.file, node=node, graph=graph)

    def _render(self) -> str:
        return _located(self.message, ", ", self.graph, node=self.node, field=self.field, file=self.file)


class StageError(DagpipeError, RuntimeError):
    """A stage failed while it ran: names the node and stage."""

    exit_code = 1

    def __init__(self, node: str, stage: str, cause: BaseException, graph: str | None = None) -> None:
        self.node = node
        self.stage = stage
        self.cause = cause
        where = f"{graph}: " if graph else ""
        super().__init__(f"{where}node '{node}' (stage '{stage}') failed: {type(cause).__name__}: {cause}")


class _PathError(DagpipeError, OSError):
    exit_code = 1

    def __init__(self, message: str, *, path: str | None = None) -> None:
        self.path = None if path is None else str(path)
        super().__init__(f"{message}" + (f" (path: {self.path})" if self.path else ""))


class CacheError(_PathError):
    """The cache cannot be used (read-only, full, corrupt)."""


class OutputError(_PathError):
    """What a command writes outside the cache (outputs, tables, a report) cannot be written."""


class CorruptEntry(DagpipeError):
    """A stored entry failed a check; ``reason`` says which."""

    def __init__(self, key: str, reason: str, provenance: Mapping[str, Any] | None = None) -> None:
        self.key = key
        self.reason = reason
        self.provenance = dict(provenance or {})
        super().__init__(f"cache entry {key} is corrupt: {reason}")
