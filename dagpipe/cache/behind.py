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
A write that fails is said once, on the next save or flush, never dropped:
that frame fails with the cache's error. The entries it could not store
stay in memory, served, and the next flush tries them again (a disk that
was full and has room again loses nothing).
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
        self._pending: set[str] = set()  # waiting entries handed to the writer and not yet back from it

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
        self._report_failure()
        with self._lock:
            info = self.waiting.save(key, outputs, provenance)
        if info.created:
            self._hand_over([key])
        return info

    def delete(self, key: str) -> None:
        self._check_writable(f"delete entry {key}")
        self.flush()  # a rolled-back run's entries: written first, so that nothing writes one after its deletion
        self.target.delete(key)

    def entries(self) -> Iterator[EntryInfo]:
        with self._lock:
            waiting = {info.key: info for info in self.waiting.entries()}
        return iter([*waiting.values(), *(info for info in self.target.entries() if info.key not in waiting)])

    def flush(self) -> None:
        """Wait until every entry saved so far is in the store below; raise the error of a write that failed.

        Entries still in memory that the writer does not hold (a failed write's, or one saved by a run that
        was interrupted before it handed the entry over) are handed to it first."""
        with self._lock:
            left = [info.key for info in self.waiting.entries() if info.key not in self._pending]
        self._hand_over(left)
        if self._writer is not None:
            self._queue.join()
        self._report_failure()

    def close(self) -> None:
        """Flush, then stop the writer."""
        try:
            self.flush()
        finally:
            if self._writer is not None:
                self._queue.put(None)
                self._writer.join()
                self._writer = None

    def _hand_over(self, keys: list[str]) -> None:
        if not keys:
            return
        if self._writer is None:
            self._writer = threading.Thread(target=self._write, name="dagpipe-write-behind", daemon=True)
            self._writer.start()
        for key in keys:
            with self._lock:
                self._pending.add(key)
            self._queue.put(key)

    def _report_failure(self) -> None:
        """Raise a failed write's error, once: the entries it left in memory are tried again on the next flush."""
        failure, self._failure = self._failure, None
        if failure is not None:
            raise failure

    def _write(self) -> None:
        while (key := self._queue.get()) is not None:
            try:
                if self._failure is None:  # after a failure the entries stay in memory, served, until the next flush
                    self._store(key)
            except DagpipeError as exc:
                self._failure = exc
            except Exception as exc:  # noqa: BLE001 - said on the next save or flush, in the run's thread
                self._failure = CacheError(f"writing entry {key} behind the run failed: {type(exc).__name__}: {exc}")
            finally:
                with self._lock:
                    self._pending.discard(key)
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
