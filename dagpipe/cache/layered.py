"""A local store in front of a remote one, and copying entries between stores."""

from __future__ import annotations

from typing import Any, Iterator, Mapping

from dagpipe.cache.store import EntryInfo, Store
from dagpipe.errors import CorruptEntry

__all__ = ["LayeredStore", "copy_entry"]


def copy_entry(source: Store, target: Store, key: str) -> EntryInfo | None:
    """Copy one entry from ``source`` into ``target`` (outputs verified on the way); None when ``source``
    has no entry of ``key``. The provenance goes with it, less what a store adds of its own."""
    info = source.lookup(key)
    if info is None:
        return None
    outputs = {port: source.load(info, port) for port in info.outputs}
    provenance = {k: v for k, v in info.provenance.items() if k != "writer"}
    return target.save(key, outputs, provenance)


class LayeredStore(Store):
    """A local store in front of a remote one. A lookup the local store misses asks the remote for the
    entry's metadata only; the entry is copied locally when its outputs are first loaded (so ``plan``
    copies nothing). A save goes to both (to the local one only with ``write_remote=False``, for
    ``dagpipe cache push`` later). A delete, as the runner makes of a damaged entry, is the local
    store's only: a damaged local copy must not cost the team's remote one, and a remote entry is
    never deleted from inside a lookup. Read-only, the remote is still read (nothing is copied)."""

    def __init__(self, local: Store, remote: Store, *, write_remote: bool = True, read_only: bool = False) -> None:
        self.local, self.remote, self.write_remote = local, remote, write_remote
        self.read_only = read_only or local.read_only
        self._remote_hits: set[str] = set()
        self._remote_damaged: set[str] = set()

    def lookup(self, key: str) -> EntryInfo | None:
        found = self.local.lookup(key)
        if found is not None:
            return found
        try:
            found = self.remote.lookup(key)
        except CorruptEntry:  # a damaged remote entry is a miss here: recomputed, then stored again (save repairs it)
            return None
        if found is not None:
            self._remote_hits.add(key)
        return found

    def load(self, info: EntryInfo, output: str) -> Any:
        if info.key not in self._remote_hits:
            return self.local.load(info, output)
        if self.read_only:
            return self.remote.load(info, output)
        try:
            local = self.local.lookup(info.key) or copy_entry(self.remote, self.local, info.key)
        except CorruptEntry:
            self._remote_damaged.add(info.key)  # recomputed by the runner, then saved over the damaged remote entry
            raise
        finally:
            self._remote_hits.discard(info.key)
        if local is None:
            raise CorruptEntry(info.key, "the remote entry vanished while it was being read")
        return self.local.load(local, output)

    def save(self, key: str, outputs: Mapping[str, Any], provenance: Mapping[str, Any]) -> EntryInfo:
        self._check_writable(f"store entry {key}")
        info = self.local.save(key, outputs, provenance)
        if self.write_remote and not self.remote.read_only:
            try:
                present = key not in self._remote_damaged and self.remote.lookup(key) is not None
            except CorruptEntry:
                present = False  # a new manifest replaces the damaged one
            self._remote_damaged.discard(key)
            if not present:
                self.remote.save(key, outputs, provenance)
        return info

    def delete(self, key: str) -> None:
        self._check_writable(f"delete entry {key}")
        self.local.delete(key)
        self._remote_hits.discard(key)

    def entries(self) -> Iterator[EntryInfo]:
        return self.local.entries()
