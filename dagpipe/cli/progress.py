"""What the commands show while they work, as hooks (:mod:`dagpipe.execution.hooks`).

On a terminal, a long command (a dataset's frames, an ablation's variants,
a tuning's trials, the cache's ``gc``, ``verify``, ``push`` and ``pull``)
draws one progress bar from rich, with counts and the time left; under
``--json``, with ``-q``, and when stderr is not a terminal there is no
bar. The lines a log keeps (each node of a graph's run, each frame, variant
and trial as it ends, a live run's events) go to stderr either way, unless
``-q``.
"""

from __future__ import annotations

import sys
from typing import Any, Iterable, Iterator, Mapping, TypeVar

from dagpipe.cli._common import err
from dagpipe.execution.hooks import Hook, NodeEvent, RunStart, TrialEvent

T = TypeVar("T")


def on_terminal() -> bool:
    return sys.stderr.isatty()


class _Bar:
    """One rich progress bar on stderr, with counts and the time left (nothing when ``shown`` is false)."""

    def __init__(self, shown: bool) -> None:
        self.shown = shown
        self._progress: Any = None
        self._task: Any = None

    def start(self, what: str, total: int | None) -> None:
        if not self.shown:
            return
        from rich.console import Console  # lazy, for start-up: rich
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

        self._progress = Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            TextColumn("left"),
            TimeRemainingColumn(),
            console=Console(stderr=True),
            transient=True,
        )
        self._progress.start()
        self._task = self._progress.add_task(what, total=total)

    def advance(self, steps: int = 1, description: str | None = None) -> None:
        if self._progress is not None:
            self._progress.update(self._task, advance=steps, **({"description": description} if description else {}))

    def print(self, text: str) -> None:
        if self._progress is not None:
            self._progress.console.print(text, markup=False, highlight=False)
        else:
            err(text)

    def stop(self) -> None:
        if self._progress is not None:
            self._progress.stop()
            self._progress = None


class NodeLines(Hook):
    """A graph's run: a line per node as it settles (on a terminal, a line per node as it starts, overwritten)."""

    def __init__(self) -> None:
        self.terminal = on_terminal()

    def node(self, event: NodeEvent) -> None:
        report, index, total = event.report, event.index, event.total
        if report.status == "running":
            if self.terminal:  # a line that the finished line overwrites
                sys.stderr.write(f"[{index}/{total}] {report.id} ({report.stage}) running...\r")
                sys.stderr.flush()
            return
        reason = f"  ({report.reason})" if report.status == "ran" and report.reason else ""
        err(
            ("\033[K" if self.terminal else "") + f"[{index:>{len(str(total))}}/{total}] {report.id:<20} {report.stage:<20} "
            f"{report.status:<7} {report.seconds:8.3f} s{reason}"
        )


class FrameLines(Hook):
    """A dataset's frames: a line per frame as it ends, and on a terminal a bar over all their stages."""

    def __init__(self, bar: bool) -> None:
        self.bar = _Bar(bar and on_terminal())
        self.frames = self.total = self.done = self.finished = 0
        self.settled: dict[str, int] = {}
        self.size: dict[str, int] = {}

    def run_started(self, run: RunStart) -> None:
        self.frames, self.total = run.frames, run.stages
        self.bar.start(f"{run.name}: frames 0/{run.frames}", run.stages)

    def executor_started(self, dashboard: str | None) -> None:
        if dashboard:
            self.bar.print(f"Dask dashboard: {dashboard}")

    def node(self, event: NodeEvent) -> None:
        self.size[event.frame] = event.total
        if event.report.status != "running":
            self.settled[event.frame] = self.settled.get(event.frame, 0) + 1
            self.done += 1
            self.bar.advance()

    def frame_finished(self, outcome: Any) -> None:
        remaining = self.size.get(outcome.name, 0) - self.settled.get(outcome.name, 0)  # a failed frame's nodes never run
        self.done += max(remaining, 0)
        self.finished += 1
        self.bar.advance(max(remaining, 0), description=f"frames {self.finished}/{self.frames}")
        state = "ok" if outcome.ok else f"FAILED at node '{outcome.node}'"
        self.bar.print(f"frame {self.finished}/{self.frames} {outcome.name}: {state} ({self.done}/{self.total} stages)")

    def run_finished(self, record: Mapping[str, Any]) -> None:
        self.bar.stop()


class _Counted(Hook):
    """A line per item as it ends, and on a terminal a bar over the run's items (its ``frames``)."""

    items = "items"

    def __init__(self, bar: bool) -> None:
        self.bar = _Bar(bar and on_terminal())

    def run_started(self, run: RunStart) -> None:
        self.bar.start(f"{run.name}: {self.items}", run.frames)

    def ended(self, line: str) -> None:
        self.bar.advance()
        self.bar.print(line)

    def run_finished(self, record: Mapping[str, Any]) -> None:
        self.bar.stop()


class VariantLines(_Counted):
    """An ablation's variants."""

    items = "variants"

    def variant_finished(self, row: Mapping[str, Any]) -> None:
        self.ended(f"{row['name']}: {row['ran']} ran, {row['cached']} cached")


class TrialLines(_Counted):
    """A tuning's trials."""

    items = "trials"

    def trial_finished(self, trial: TrialEvent) -> None:
        self.ended(f"trial {trial.number}: {trial.value:.6g} (best {trial.best:.6g})")


class LivePrinter(Hook):
    """A live run (``--follow``): what each event says, a line each (a failure even with ``-q``)."""

    def __init__(self, quiet: bool, folder: str) -> None:
        self.quiet, self.folder = quiet, folder

    def live(self, event: Any) -> None:
        if event.kind == "failed":
            err(f"error: {event.text} (tried again when its files change; the frames after it wait)")
        elif self.quiet:
            return
        elif event.kind == "done":
            err(f"frame {event.frame}: " + ("; ".join(event.lines) or "done"))
        elif event.kind == "cached":
            err(f"{event.text} already done (cached), up to frame {event.frame}")
        elif event.kind == "idle":
            err(f"still following {self.folder}: {event.text}")
        else:
            err(f"frame {event.frame} {event.text}")


def counted(items: Iterable[T], total: int | None, what: str, shown: bool) -> Iterator[T]:
    """``items`` as they come, with a bar over ``total`` of them on a terminal when ``shown``."""
    bar = _Bar(shown and on_terminal())
    bar.start(what, total)
    try:
        for item in items:
            yield item
            bar.advance()
    finally:
        bar.stop()
