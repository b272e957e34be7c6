"""A store that writes behind the run: a save returns at once, a thread writes the entry.

A live run (``dagpipe run --follow``) wants a frame's outputs as soon as
they are computed; writing each entry into the cache directory (zarr
encoding, compression, files, a rename) is on that path. A
:class:`WriteBehindStore` in front of the cache's store keeps each saved
entry in memory (encoded, digested and copied, as :class:`MemoryStore`
does, so the next node's key is known at once), hands it to one writer
thread, and serves it from memory until the writer has stored it.

What survives a kill: every entry the writer finished, each complete
(the store below writes atomically); entries still waiting are lost, and
a resumed run computes them again (same keys, same values). A run's
records (:meth:`~dagpipe.execution.compute.Execution.commit`) wait for
:meth:`flush`, so the history never names an entry that is not stored.
A write that fails is said on the next save or flush, never dropped: the
run fails with the cache's error.
"""

from __future__ import annotations

import queue
import threading
from typing import Any, Iterator, Mapping

from dagpipe.cache.memory import MemoryStore
from dagpipe.cache.store import EntryInfo, Store
from dagpipe.errors import CacheError, CorruptEntry, DagpipeError

__all__ = ["WriteBehindStore"]


class WriteBehindStore(Store):
    """``target`` with its saves written by a thread (see the module's notes); at most ``depth`` entries wait,
    a save beyond that waits for the writer (memory stays bounded when the disk is slower than the run)."""

    def __init__(self, target: Store, *, depth: int = 64) -> None:
        self.target = target
        self.read_only = target.read_only
        self.waiting = MemoryStore()
        self._lock = threading.Lock()  # between the writer's hand-over to the target and a read of a waiting entry
        self._queue: queue.Queue[str | None] = queue.Queue(depth)
        self._writer: threading.Thread | None = None
        self._failure: DagpipeError | None = None
        self._written: set[str] = set()  # entries that waited here and are now stored below

    def lookup(self, key: str) -> EntryInfo | None:
        with self._lock:
            found = self.waiting.lookup(key)
        return found if found is not None else self.target.lookup(key)

    def load(self, info: EntryInfo, output: str) -> Any:
        with self._lock:
            if self.waiting.lookup(info.key) is not None:
                return self.waiting.load(info, output)
        if info.key in self._written:  # the info is the waiting entry's: the stored one's says where it lies
            stored = self.target.lookup(info.key)
            if stored is None:
                raise CorruptEntry(info.key, "the entry vanished while it was being written")
            info = stored
        return self.target.load(info, output)

    def save(self, key: str, outputs: Mapping[str, Any], provenance: Mapping[str, Any]) -> EntryInfo:
        self._check_writable(f"store entry {key}")
        self._raise_failure()
        with self._lock:
            info = self.waiting.save(key, outputs, provenance)
        if info.created:
            if self._writer is None:
                self._writer = threading.Thread(target=self._write, name="dagpipe-write-behind", daemon=True)
                self._writer.start()
            self._queue.put(key)
        return info

    def delete(self, key: str) -> None:
        self._check_writable(f"delete entry {key}")
        self.flush()  # a rolled-back run's entries: written first, so that nothing writes one after its deletion
        self.target.delete(key)

    def entries(self) -> Iterator[EntryInfo]:
        with self._lock:
            waiting = list(self.waiting.entries())
        return iter([*waiting, *self.target.entries()])

    def flush(self) -> None:
        """Wait until every entry saved so far is in the store below; raise the error of a write that failed."""
        if self._writer is not None:
            self._queue.join()
        self._raise_failure()

    def close(self) -> None:
        """Flush, then stop the writer."""
        try:
            self.flush()
        finally:
            if self._writer is not None:
                self._queue.put(None)
                self._writer.join()
                self._writer = None

    def _raise_failure(self) -> None:
        if self._failure is not None:
            raise self._failure

    def _write(self) -> None:
        while (key := self._queue.get()) is not None:
            try:
                if self._failure is None:  # after a failure the entries stay in memory, served, not written
                    self._store(key)
            except DagpipeError as exc:
                self._failure = exc
            except Exception as exc:  # noqa: BLE001 - said on the next save or flush, in the run's thread
                self._failure = CacheError(f"writing entry {key} behind the run failed: {type(exc).__name__}: {exc}")
            finally:
                self._queue.task_done()
        self._queue.task_done()

    def _store(self, key: str) -> None:
        info = self.waiting.lookup(key)
        assert info is not None, f"entry {key} left memory before it was written"
        values = {port: self.waiting.load(info, port) for port in info.outputs}
        stored = self.target.save(key, values, info.provenance)
        for port, record in info.outputs.items():
            if stored.digest(port) != record["digest"]:  # the key's consumers were keyed with the digest held here
                raise CacheError(f"entry {key}: output '{port}' was stored with digest {stored.digest(port)}, not {record['digest']}")
        with self._lock:
            self.waiting.delete(key)
            self._written.add(key)
