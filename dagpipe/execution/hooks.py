"""Lifecycle hooks: one interface for everything that watches runs.

A :class:`Hook` has a method per event, each doing nothing by default, so a
hook defines only the events it cares about:

- :meth:`Hook.run_started` and :meth:`Hook.run_finished`, once per run (a
  graph, a dataset's frames, an ablation, a tuning); the end gets the run's
  record (:mod:`dagpipe.execution.records`);
- :meth:`Hook.node`, when a node starts computing and when it settles (ran,
  cached, failed);
- :meth:`Hook.frame_finished`, as each frame of a dataset (or variant of an
  ablation) ends;
- :meth:`Hook.variant_finished` and :meth:`Hook.trial_finished`, per variant
  of an ablation and per trial of a tuning;
- :meth:`Hook.executor_started`, once a pool or cluster is up;
- :meth:`Hook.live`, for each event of a live run (``--follow``).

The command line's progress display, its live-mode printer and the trackers
that plugins register (entry-point group ``dagpipe.hooks``, such as the MLflow
tracker) are all hooks. A hook that raises does not stop the run: it is said
once, as a warning, and that hook hears no more events of the run.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable, Iterable, Mapping

from dagpipe.errors import InputError

if TYPE_CHECKING:
    from dagpipe.execution.compute import NodeReport
    from dagpipe.execution.follow import Event
    from dagpipe.execution.scheduler import FrameOutcome, FrameProgress

__all__ = ["Hook", "Hooks", "NodeEvent", "RunStart", "TrialEvent", "hook_plugins", "load_hooks", "node_events"]

log = logging.getLogger("dagpipe")

HOOK_GROUP = "dagpipe.hooks"


@dataclass(frozen=True)
class RunStart:
    run_id: str
    kind: str  # "run", "frames", "ablation", "tuning"
    name: str  # the graph's, the spec's or the tuning's
    frames: int  # frames (or variants) in the run; 1 for a graph
    stages: int  # node runs in all, over its frames (0 when not known ahead: a tuning)


@dataclass(frozen=True)
class NodeEvent:
    frame: str  # the frame's (or variant's) name; "" for a graph run on its own
    report: "NodeReport"  # status "running" when it starts, else how it settled
    index: int  # its place in its frame's order, from 1
    total: int  # nodes in its frame


@dataclass(frozen=True)
class TrialEvent:
    number: int
    value: float  # the objective of this trial
    best: float  # the best so far


class Hook:
    """Watches runs; override the events needed (see the module's docstring)."""

    def run_started(self, run: RunStart) -> None:
        """A run begins."""

    def node(self, event: NodeEvent) -> None:
        """A node starts computing, or settles."""

    def frame_finished(self, outcome: "FrameOutcome") -> None:
        """A frame (or an ablation's variant) ends."""

    def variant_finished(self, row: Mapping[str, Any]) -> None:
        """An ablation's variant ends, with its row (name, changes, metrics, ran, cached, seconds)."""

    def trial_finished(self, trial: TrialEvent) -> None:
        """A tuning's trial ends."""

    def executor_started(self, dashboard: str | None) -> None:
        """A pool or cluster is up (``dashboard``: Dask's, when it has one)."""

    def live(self, event: "Event") -> None:
        """A live run (``--follow``) saw something: a frame done, waiting, failed, idle."""

    def run_finished(self, record: Mapping[str, Any]) -> None:
        """A run ends, ok or failed, with its record."""


class Hooks(Hook):
    """Several hooks heard as one, in order; one that raises is said once and heard no more."""

    def __init__(self, hooks: Iterable[Hook] = ()) -> None:
        self.hooks = [h for h in hooks if h is not None]
        self._failed: set[int] = set()

    @classmethod
    def of(cls, hooks: "Hook | Iterable[Hook] | None") -> "Hooks":
        """``hooks`` as a :class:`Hooks` (None: none)."""
        if isinstance(hooks, Hooks):
            return hooks
        if hooks is None:
            return cls()
        return cls([hooks] if isinstance(hooks, Hook) else hooks)

    def _call(self, event: str, *args: Any) -> None:
        for hook in self.hooks:
            if id(hook) in self._failed:
                continue
            try:
                getattr(hook, event)(*args)
            except Exception as exc:  # noqa: BLE001  (a watcher's failure must not stop the run it watches)
                self._failed.add(id(hook))
                name = getattr(hook, "name", type(hook).__name__)
                log.warning("hook %s failed on %s and is left out for the rest of the run: %s: %s", name, event, type(exc).__name__, exc)

    def run_started(self, run: RunStart) -> None:
        self._call("run_started", run)

    def node(self, event: NodeEvent) -> None:
        self._call("node", event)

    def frame_finished(self, outcome: "FrameOutcome") -> None:
        self._call("frame_finished", outcome)

    def variant_finished(self, row: Mapping[str, Any]) -> None:
        self._call("variant_finished", row)

    def trial_finished(self, trial: TrialEvent) -> None:
        self._call("trial_finished", trial)

    def executor_started(self, dashboard: str | None) -> None:
        self._call("executor_started", dashboard)

    def live(self, event: "Event") -> None:
        self._call("live", event)

    def run_finished(self, record: Mapping[str, Any]) -> None:
        self._call("run_finished", record)


def node_events(hooks: Hook) -> Callable[["FrameProgress", "NodeReport"], None]:
    """The scheduler's per-node callback, told to ``hooks`` as :class:`NodeEvent`."""
    return lambda frame, report: hooks.node(NodeEvent(frame.frame.name, report, frame.index[report.id], len(frame.order)))


def hook_plugins() -> dict[str, Any]:
    """The hooks that installed packages register (entry-point group ``dagpipe.hooks``), by name; each entry
    point names a :class:`Hook` class or a factory taking no arguments."""
    from importlib.metadata import entry_points  # lazy, for start-up: importlib.metadata

    return {point.name: point for point in entry_points(group=HOOK_GROUP)}


def load_hooks(names: Iterable[str]) -> list[Hook]:
    """The plugin hooks ``names`` (``--hook NAME``, ``$DAGPIPE_HOOKS``), made; an unknown name or a plugin that
    cannot start is an :class:`~dagpipe.errors.InputError` naming the installed ones."""
    wanted = list(dict.fromkeys(n.strip() for n in names if n.strip()))  # a name given twice would track every run twice
    if not wanted:
        return []
    found = hook_plugins()
    made = []
    for name in wanted:
        if name not in found:
            known = ", ".join(sorted(found)) or "none installed"
            raise InputError(
                f"no hook '{name}' (installed: {known}); a package registers one under the '{HOOK_GROUP}' entry points", field="hook"
            )
        try:
            made.append(found[name].load()())
        except InputError:
            raise
        except Exception as exc:  # noqa: BLE001  (a plugin's own failure to start, said with its name)
            raise InputError(f"hook '{name}' cannot start: {type(exc).__name__}: {exc}", field="hook") from None
    return made
