"""A store in this process's memory, for tests and notebooks."""

from __future__ import annotations

import dataclasses
from typing import Any, Iterator, Mapping

import numpy as np

from dagpipe.cache.store import EntryInfo, Store, check_key
from dagpipe.errors import CorruptEntry
from dagpipe.model.data import decode, encode
from dagpipe.model.hashing import digest_arrays

__all__ = ["MemoryStore"]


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
