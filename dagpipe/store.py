"""The entry store: the :class:`Store` interface every cache's storage implements, the entries'
metadata (:class:`EntryInfo`), and the in-memory store.

The local store, a directory of zarr groups, is :mod:`dagpipe._zarr_store`
(opened by :func:`open_store` or :class:`dagpipe.cache.Cache`); the
conformance tests every store passes are in :mod:`dagpipe.testing`.
"""

from __future__ import annotations

import dataclasses
import errno
import os
from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterator, Mapping

import numpy as np

from .data import decode, encode
from .errors import CacheError, CorruptEntry
from .hashing import digest_arrays, is_digest

if TYPE_CHECKING:
    from ._object_store import ObjectStore
    from ._zarr_store import LocalZarrStore

__all__ = ["EntryInfo", "LayeredStore", "MemoryStore", "Store", "copy_entry", "open_store", "os_error", "safe_component", "CorruptEntry"]


@dataclass(frozen=True)
class EntryInfo:
    """What an entry's metadata says, without reading its arrays."""

    key: str
    outputs: Mapping[str, Mapping[str, Any]]
    provenance: Mapping[str, Any]
    path: Path | None  # where it lies, for a store in files
    nbytes: int
    created: bool = False  # save() made this entry (rather than finding it stored by another process)

    def digest(self, output: str) -> str:
        return str(self.outputs[output]["digest"])


class Store(ABC):
    """Entries by key: what the runner needs of a cache's storage. A miss is ``None``, never an
    exception; a damaged entry raises :class:`CorruptEntry`. ``read_only`` stores refuse
    :meth:`save` and :meth:`delete`. The conformance tests every implementation must pass are in
    :mod:`dagpipe.testing`.
    """

    read_only: bool = False

    @abstractmethod
    def lookup(self, key: str) -> EntryInfo | None:
        """Metadata of ``key`` after a cheap check; raises :class:`CorruptEntry`."""

    @abstractmethod
    def load(self, info: EntryInfo, output: str) -> Any:
        """One output's value, verified against its recorded digest."""

    @abstractmethod
    def save(self, key: str, outputs: Mapping[str, Any], provenance: Mapping[str, Any]) -> EntryInfo:
        """Store ``outputs`` under ``key`` atomically and return the entry (a second writer of a key succeeds)."""

    @abstractmethod
    def delete(self, key: str) -> None:
        """Remove the entry of ``key``, if there is one."""

    @abstractmethod
    def entries(self) -> Iterator[EntryInfo]:
        """Every entry; a damaged one with ``provenance["corrupt"]`` saying why."""

    def _check_writable(self, doing: str) -> None:
        if self.read_only:
            raise CacheError(f"the cache was opened read-only; cannot {doing}")


def check_key(key: str) -> None:
    if not is_digest(key):
        raise ValueError(f"not a cache key: {key!r}")


class MemoryStore(Store):
    """Entries in this process's memory, for tests and notebooks: nothing is written to disk, and
    worker processes cannot share it. Values are encoded as in a file store, so what comes back
    is what a file store would give."""

    def __init__(self, *, read_only: bool = False) -> None:
        self.read_only = read_only
        self._entries: dict[str, tuple[EntryInfo, dict[str, dict[str, np.ndarray]]]] = {}

    def lookup(self, key: str) -> EntryInfo | None:
        check_key(key)
        found = self._entries.get(key)
        return None if found is None else found[0]

    def load(self, info: EntryInfo, output: str) -> Any:
        found = self._entries.get(info.key)
        if found is None:
            raise CorruptEntry(info.key, "the entry was deleted")
        record, arrays = info.outputs[output], found[1][output]
        digest = digest_arrays(record["layout"], arrays)
        if digest != record["digest"]:
            raise CorruptEntry(info.key, f"output '{output}' has digest {digest}, {record['digest']} was recorded")
        return decode(record["layout"], arrays)

    def save(self, key: str, outputs: Mapping[str, Any], provenance: Mapping[str, Any]) -> EntryInfo:
        self._check_writable(f"store entry {key}")
        check_key(key)
        if key in self._entries:
            return dataclasses.replace(self._entries[key][0], created=False)
        records, stored, nbytes = {}, {}, 0
        for port, value in outputs.items():
            arrays, layout = encode(value, prefix=port)
            arrays = {name: np.array(a, copy=True) for name, a in arrays.items()}  # the caller's arrays may change
            records[port] = {"digest": digest_arrays(layout, arrays), "layout": layout, "type": layout.get("type")}
            stored[port] = arrays
            nbytes += sum(a.nbytes for a in arrays.values())
        info = EntryInfo(key, records, dict(provenance), None, nbytes)
        self._entries[key] = (info, stored)
        return dataclasses.replace(info, created=True)

    def delete(self, key: str) -> None:
        self._check_writable(f"delete entry {key}")
        self._entries.pop(key, None)

    def entries(self) -> Iterator[EntryInfo]:
        return iter([info for info, _ in self._entries.values()])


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


_MAX_COMPONENT = 100


def safe_component(name: str) -> str:
    """``name`` as one path component: characters other than letters, digits and ``-_.=,+`` become ``_``;
    a name longer than 100 characters keeps its first 80 and a digest of the whole (file systems take 255 bytes)."""
    safe = "".join(c if c.isascii() and (c.isalnum() or c in "-_.=,+") else "_" for c in name).lstrip(".") or "_"
    if len(safe) > _MAX_COMPONENT:
        import xxhash

        safe = f"{safe[:80]}-{xxhash.xxh3_64_hexdigest(name.encode())}"
    return safe


def os_error(exc: OSError, path: Path, doing: str) -> CacheError:
    if exc.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG):
        return CacheError(f"no space left (disk full, quota or file size limit) while {doing}; free space or point --cache elsewhere", path=str(path))
    if exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        return CacheError(f"the cache is not writable while {doing}; fix its permissions or point --cache elsewhere", path=str(path))
    return CacheError(f"{exc.strerror or exc} while {doing}", path=str(path))


def open_store(root: str | os.PathLike[str] | None) -> "LocalZarrStore | ObjectStore":
    """The store at ``root`` (a directory or an object-store URL), ``$DAGPIPE_CACHE`` or ``./cache``
    (for maintenance: ``ls``, ``du``, ``gc``, ``verify``)."""
    from ._object_store import ObjectStore, cache_location
    from ._zarr_store import LocalZarrStore

    url, directory = cache_location(root)
    return ObjectStore(url) if url is not None else LocalZarrStore(str(directory))
