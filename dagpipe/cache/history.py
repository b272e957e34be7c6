"""The run history of a cache: the last run of each node (what ``plan`` and the run's reasons
compare with) and what each node did in a graph's last run (what ``dagpipe show`` colours).

It is kept apart from the entries: an entry is content addressed and never changes, the
history is rewritten by every run. Records live as small JSON files under a directory, or in
memory (``root`` None).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

from dagpipe.errors import CacheError
from dagpipe.fileio import os_error, read_json, safe_component, write_text
from dagpipe.model.hashing import canonical_json

__all__ = ["RunHistory"]

_ANY_GRAPH = "@any"  # graph names are sanitised to [A-Za-z0-9_.-], so this cannot clash
_STATUSES = "@statuses"


class RunHistory:
    """``nodes/<graph>/<node>.json`` under ``root``: the last run of each node in each graph, and of a
    node of that id in any graph (``@any``)."""

    def __init__(self, root: str | Path | None) -> None:
        self.root = None if root is None else Path(root)
        self._memory: dict[tuple[str, str], dict[str, Any]] = {}

    def _path(self, graph: str, node: str) -> Path:

        assert self.root is not None
        return self.root / safe_component(graph) / f"{node}.json"

    def last_run(self, graph: str, node: str, *, any_graph: bool = True) -> dict[str, Any] | None:
        """The last run of ``node`` in ``graph``, else (``any_graph``) of a node of that id in any graph."""
        places = [graph, *([_ANY_GRAPH] if any_graph else [])]
        for place in places:
            if self.root is None:
                if (place, node) in self._memory:
                    return dict(self._memory[(place, node)])
                continue
            try:
                record: dict[str, Any] | None = read_json(self._path(place, node))
                return record
            except (OSError, ValueError):
                continue
        return None

    def record_run(self, graph: str, node: str, record: Mapping[str, Any], *, any_graph: bool = True) -> None:

        for place in [graph, *([_ANY_GRAPH] if any_graph else [])]:
            if self.root is None:
                self._memory[(place, node)] = dict(record)
                continue
            path = self._path(place, node)
            try:
                path.parent.mkdir(parents=True, exist_ok=True)
                write_text(path, canonical_json(record))
            except OSError as exc:
                raise os_error(exc, path, f"recording the run of node '{node}'") from None

    def record_statuses(self, graph: str, statuses: Mapping[str, str]) -> None:
        """What each node did in the last run of ``graph``.

        Best effort: a fully cached run on a read-only cache must still work.
        """
        try:
            self.record_run(graph, _STATUSES, dict(statuses), any_graph=False)
        except CacheError:
            pass

    def last_statuses(self, graph: str) -> dict[str, str]:
        return self.last_run(graph, _STATUSES, any_graph=False) or {}
