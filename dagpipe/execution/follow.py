"""Following a dataset's folder as it fills: each frame runs once it is complete, after the one before.

``dagpipe run GRAPH --follow DIR`` (a camera, or a UAV's companion
computer, writing frames into ``DIR``) is a loop of :meth:`Follower.look`.
The graph's dataset node lists ``DIR``'s frames (its config's
``dataset_follow``, see :mod:`dagpipe.model.dataset`); the frames run in the
order of that list, one at a time, each continuing the state of the frame
before (``previous:`` wiring). A frame runs when every file its configs
name exists and has not changed for ``settle_s``, so a file still being
written is not read (a frame's clock starts at the first look that
sees its files as they are; ``settle_s`` later it runs, so a resumed run
goes through its backlog after one wait). The folder is listed again only
when what the listing reads has changed (:class:`_ListingMemo`), so an idle
run on a folder of thousands of other files costs a few stat calls a look.
A frame that fails is reported once and tried
again when its files change (or after ``retry_s``); the frames after it
wait; when nothing is done for ``quiet_s`` the run says where it stands.
Only the last frame's run is kept in memory: of the others, their JSON
records (for ``dataset.json``, written at most every ``write_s`` while
frames keep coming, and when the run stops). Mistakes of the whole run (an
out directory inside the cache, an unknown target) end it before any frame.

Stopping (Ctrl-C) between or inside frames loses nothing: what a frame
computed is in the cache, and the same command resumes, the frames done
coming from the cache.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import stat
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dagpipe.cache import open_cache
from dagpipe.cache.behind import WriteBehindStore
from dagpipe.cache.memory import MemoryStore
from dagpipe.errors import InputError
from dagpipe.execution.compute import RunResult, check_out_dir, check_targets
from dagpipe.execution.hooks import Hooks
from dagpipe.model.dataset import Frame, expand_frames, follow_dataset
from dagpipe.model.graph import Graph
from dagpipe.model.primitives import file_fields

__all__ = ["Follower", "Event"]

log = logging.getLogger("dagpipe")


@dataclass(frozen=True)
class Event:
    """What a look at the folder did: ``kind`` is ``done`` (a frame ran; ``lines`` are its outputs'
    headlines), ``cached`` (frames a resumed run found done), ``waiting`` (a file is missing), ``failed``
    or ``idle`` (nothing done for a while)."""

    kind: str
    frame: str
    text: str = ""
    lines: tuple[str, ...] = ()


def files_state(frame: Frame) -> tuple[tuple[str, str, str, tuple[int, int] | None], ...]:
    """Every file the frame's configs name, with its size and modification time (None: not there)."""
    state: list[tuple[str, str, str, tuple[int, int] | None]] = []
    for node in frame.graph.nodes.values():
        for name in file_fields(type(node.config)):
            path = getattr(node.config, name)
            if not path:
                continue
            try:
                info = os.stat(path)
            except OSError:
                state.append((node.id, name, str(path), None))
            else:
                state.append((node.id, name, str(path), (info.st_size, info.st_mtime_ns)))
    return tuple(state)


class _ListingMemo:
    """The last listing of the dataset's frames, and the state of everything it read.

    A listing reads the dataset node's files (its folder, a trajectory it
    appends to) and, through patterns such as ``left/{frame}.png``, the
    folders under them: their status (modification and change time, inode,
    size) is the listing's key, and a folder's subfolders are only read
    again when its own status changes. Like git's "racy clean" entries, a
    status younger than ``racy_s`` at the time of the listing proves
    nothing (a file added within the same clock tick leaves a folder's
    time as it was), so such a listing is not reused.
    """

    racy_s = 2.0

    def __init__(self) -> None:
        self.frames: list[Frame] | None = None
        self.state: tuple[Any, ...] = ()
        self.listed_ns = 0
        self._subfolders: dict[str, tuple[tuple[Any, ...], list[str]]] = {}

    def lookup(self, graph: Graph) -> tuple[list[Frame] | None, tuple[Any, ...]]:
        """The listing if nothing it read has changed (else None), and the state now.

        A dataset node that names no file of its listing (no file field) is listed on every look."""
        state = self._state(graph)
        if not state:
            return None, state
        newest = max((entry[1][0] for entry in state if entry[1] is not None), default=0)
        fresh = self.frames is not None and state == self.state and newest + self.racy_s * 1e9 < self.listed_ns
        return (self.frames if fresh else None), state

    def store(self, frames: list[Frame], state: tuple[Any, ...], listed_ns: int) -> None:
        self.frames, self.state, self.listed_ns = frames, state, listed_ns

    def _state(self, graph: Graph) -> tuple[Any, ...]:
        roots = [
            str(getattr(node.config, name))
            for node in graph.nodes.values()
            if callable(getattr(node.config, "dataset_frames", None))
            for name in file_fields(type(node.config))
            if getattr(node.config, name)
        ]
        state: list[tuple[str, tuple[Any, ...] | None]] = []
        seen: set[tuple[int, int]] = set()
        while roots:
            path = roots.pop()
            try:
                info = os.stat(path)
            except OSError:
                state.append((path, None))
                continue
            if (info.st_dev, info.st_ino) in seen:  # a link back up the tree
                continue
            seen.add((info.st_dev, info.st_ino))
            key = (max(info.st_mtime_ns, info.st_ctime_ns), info.st_mtime_ns, info.st_ino, info.st_size)
            state.append((path, key))
            if not stat.S_ISDIR(info.st_mode):
                continue
            known = self._subfolders.get(path)
            if known is None or known[0] != key:
                try:
                    with os.scandir(path) as entries:
                        known = (key, [e.path for e in entries if e.is_dir()])
                except OSError:
                    known = (key, [])
                self._subfolders[path] = known
            roots += known[1]
        return tuple(sorted(state, key=lambda entry: entry[0]))


def headlines(result: RunResult) -> list[str]:
    """One line per exported output whose type has ``headline()`` (what a live run prints per frame)."""
    lines = []
    for node_id in result.graph.outputs:
        node = result.graph.nodes[node_id]
        for port, spec in node.stage.outputs.items():
            if callable(getattr(spec.type, "headline", None)) and node_id in result.reports:
                value = result.output(node_id, port)
                if value is not None:
                    lines.append(value.headline())
    return lines


@dataclass
class Follower:
    """The frames of ``directory`` run as they arrive (see the module's notes)."""

    graph: Graph
    directory: str
    cache: Any
    out_dir: Path
    targets: list[str] | None = None
    retry_s: float = 60.0
    settle_s: float = 1.0
    write_s: float = 10.0
    quiet_s: float = 60.0
    hooks: Any = None  # a Hook (dagpipe.execution.hooks): each event of the live run, and each frame's run
    records: list[dict[str, Any]] = field(default_factory=list)  # the done frames', as dataset.json holds them
    warnings: int = 0
    failing: str | None = None  # the frame that failed and waits for its files to change
    _last: RunResult | None = None
    _done: set[str] = field(default_factory=set)
    _seen: dict[str, tuple[tuple[Any, ...], float]] = field(default_factory=dict)  # frame -> its files' state, and since when
    _failed: dict[str, tuple[tuple[Any, ...], float]] = field(default_factory=dict)
    _said: set[tuple[str, str]] = field(default_factory=set)
    _cached: list[str] = field(default_factory=list)  # frames found done since the last event
    _start: float = field(default_factory=time.perf_counter)
    _written: float = 0.0  # when dataset.json was last written
    _progress: float = field(default_factory=time.monotonic)  # when a frame was last done (or the run started)
    _unwritten: bool = False
    _listing: _ListingMemo = field(default_factory=_ListingMemo)

    def __post_init__(self) -> None:

        if not os.path.isdir(self.directory):
            raise InputError("--follow needs the folder the frames are written to", field="follow", file=self.directory)
        cache = open_cache(self.cache)
        check_out_dir(self.out_dir, cache)  # mistakes of the whole run end it, before any frame
        # the cache's writes are off most of a frame's path: a thread writes each entry while the frame's later
        # stages and its export run (its records then wait for the last of them)
        self.cache = cache if isinstance(cache.store, MemoryStore) else dataclasses.replace(cache, store=WriteBehindStore(cache.store))
        check_targets(self.graph, self.targets)
        self.graph = follow_dataset(self.graph, self.directory)
        self.hooks = Hooks.of(self.hooks)

    def look(self) -> list[Event]:
        """List the folder once and run the frames that are ready, in order; each event is also told to the hooks."""
        events = self._look()
        for event in events:
            self.hooks.live(event)
        return events

    def _look(self) -> list[Event]:
        now = time.monotonic()
        frames, listing_state = self._listing.lookup(self.graph)
        if frames is None:
            listed_ns = time.time_ns()
            frames = expand_frames(self.graph, allow_empty=True, listed_only=self._done) or []
            self._listing.store(frames, listing_state, listed_ns)
        listed = [f.name for f in frames]
        done_at = [i for i, name in enumerate(listed) if name in self._done]
        after = max(done_at, default=-1)
        early = next((name for name in listed[: max(after, 0)] if name not in self._done), None)
        if early is not None:
            raise InputError(
                f"frame '{early}' appeared before frames already processed (its name sorts earlier): a flight's frames "
                "must arrive in the order of their names",
                field="follow",
                file=self.directory,
            )
        pending = frames[after + 1 :]
        states = {}
        for frame in pending:  # every waiting frame's clock starts at the first look that sees its files as they are
            state = files_state(frame)
            states[frame.name] = state
            if self._seen.get(frame.name, ((), 0.0))[0] != state:
                self._seen[frame.name] = (state, now)
        events: list[Event] = []
        waiting = False
        for frame in pending:
            event = self._try(frame, states[frame.name], now)
            if event is None:
                waiting = True
                break
            if event.kind == "cached":
                self._cached.append(frame.name)
                continue
            events += self._cached_event()
            events.append(event)
            if event.kind != "done":
                waiting = True
                break
        if not waiting:  # every listed frame is done: say what came from the cache
            events += self._cached_event()
        if self._unwritten and (not waiting or now - self._written >= self.write_s):
            self.flush()
        if now - self._progress >= self.quiet_s:  # no silent stall: say where the run stands
            self._progress = now
            last = self.records[-1]["name"] if self.records else None
            events.append(
                Event(
                    "idle",
                    last or "",
                    f"{len(pending)} frame{'s' * (len(pending) != 1)} listed after "
                    + (f"frame {last}" if last else "the start")
                    + f", none done for {self.quiet_s:g} s",
                )
            )
        return events

    def _cached_event(self) -> list[Event]:
        if not self._cached:
            return []
        count, last = len(self._cached), self._cached[-1]
        self._cached.clear()
        return [Event("cached", last, f"{count} frame{'s' * (count != 1)}")]

    def _try(self, frame: Frame, state: tuple[Any, ...], now: float) -> Event | None:
        """Run ``frame`` if it is ready; None when it is not (yet), or an event."""
        missing = [(node, name, path) for node, name, path, info in state if info is None]
        if missing:
            node, name, path = missing[0]
            if (frame.name, path) in self._said:
                return None
            self._said.add((frame.name, path))
            return Event("waiting", frame.name, f"waits for {path} (node '{node}', field '{name}')")
        if now - self._seen[frame.name][1] < self.settle_s:  # its files changed less than settle_s ago: perhaps still being written
            return None
        failed = self._failed.get(frame.name)
        if failed is not None and failed[0] == state and now - failed[1] < self.retry_s:
            return None
        from dagpipe.execution.executors import run_frames  # lazy, for start-up: dagpipe.execution.executors

        still = max((info[1] for _, _, _, info in state if info is not None), default=time.time_ns())
        try:
            result = run_frames([frame], self.cache, targets=self.targets, out_dir=self.out_dir, after=self._last, hooks=self.hooks)
            outcome = result.frames[0]
            error = outcome.error
        except InputError as exc:  # a file that went away between the look and the run, an unreadable input
            outcome, error = None, f"frame '{frame.name}': {exc}"
        if outcome is None or not outcome.ok or outcome.result is None:
            self._failed[frame.name] = (state, now)
            self.failing = frame.name
            return Event("failed", frame.name, error or "failed")
        self._failed.pop(frame.name, None)
        self._seen.pop(frame.name, None)
        self.failing = None
        run = outcome.result
        # from the last change of its files (their clock, as the writer's) to its outputs written
        self.records.append(
            {
                **outcome.as_json(),
                "since_files_s": self._since(frame.name, still),
                "finished_s": round(time.perf_counter() - self._start, 3),  # on the live run's clock, not the frame's
            }
        )
        self.warnings += sum(len(w) for w in run.warnings.values())
        self._done.add(frame.name)
        self._last = run  # the only run kept: the next frame continues its state
        self._progress = now
        self._unwritten = True
        if all(s == "cached" for s in run.status.values()):
            return Event("cached", frame.name)
        return Event("done", frame.name, lines=tuple(headlines(run)))

    def _since(self, frame: str, changed_ns: int) -> float | None:
        """Seconds from the files' last change to now, by their modification times; None when those lie in this
        machine's future (another machine's clock wrote them: the difference would measure the clocks)."""
        seconds = (time.time_ns() - changed_ns) / 1e9
        if seconds >= 0:
            return round(seconds, 3)
        log.warning(
            "frame '%s': its files were modified %.1f s ahead of this machine's clock (written by a machine whose clock "
            "differs?): its since_files_s is left out; synchronise the clocks (NTP) to measure it",
            frame,
            -seconds,
        )
        return None

    def close(self) -> None:
        """Write the summary and the cache entries still being written; what a stop runs."""
        try:
            self.flush()
        finally:
            if isinstance(self.cache.store, WriteBehindStore):
                self.cache.store.close()

    def flush(self) -> None:
        """Write ``dataset.json`` and ``frames.md`` of the frames done (at most every ``write_s`` while frames keep coming)."""
        from dagpipe.execution.executors import FramesResult  # lazy, for start-up: dagpipe.execution.executors

        if self.records:
            FramesResult(self.graph.name, [], "local", time.perf_counter() - self._start, self.out_dir, records=self.records).write(
                self.out_dir
            )
        self._written, self._unwritten = time.monotonic(), False
