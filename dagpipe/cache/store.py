"""The entry store's interface: :class:`Store`, which every cache's storage implements, and the
entries' metadata (:class:`EntryInfo`).

The stores are beside it: in memory (:mod:`dagpipe.cache.memory`), a local
directory of zarr groups (:mod:`dagpipe.cache.local`), object storage
(:mod:`dagpipe.cache.objects`), a local one in front of a remote one
(:mod:`dagpipe.cache.layered`); :func:`dagpipe.cache.open_store` opens one by
path or URL, and the conformance tests every store passes are in
:mod:`dagpipe.cache.testing`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Mapping

from dagpipe.errors import CacheError, CorruptEntry
from dagpipe.model.hashing import is_digest

__all__ = ["EntryInfo", "Store", "check_key", "CorruptEntry"]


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
    :mod:`dagpipe.cache.testing`.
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

    def flush(self) -> None:
        """Return once every entry saved so far is stored (a store that writes behind the run waits for its
        writer, :class:`~dagpipe.cache.behind.WriteBehindStore`); most stores store on save."""
        return None

    def _check_writable(self, doing: str) -> None:
        if self.read_only:
            raise CacheError(f"the cache was opened read-only; cannot {doing}")


def check_key(key: str) -> None:
    if not is_digest(key):
        raise ValueError(f"not a cache key: {key!r}")
