"""The cache on object storage (S3, GCS, Azure, MinIO, ``memory://``, ``file://``): zarr v3 through fsspec.

Object stores have no rename and no listing worth relying on, so an entry is
committed by the one object written last::

    <prefix>/entries/<k[:2]>/<key>/<writer>/       a zarr group: one packed uint8 array per output
                                                   (as the local store's), written first
    <prefix>/entries/<k[:2]>/<key>/manifest.json   written last: format, key, the writer's directory,
                                                   outputs (layout, digest, where each array lies),
                                                   provenance, the size of every object, the time

An entry exists when its manifest does; a reader reads the manifest (one
request), then only the objects it names, and checks their sizes and each
output's content digest, so a writer killed at any point leaves nothing a
reader accepts (objects without a manifest are invisible, and removed by
``gc`` once older than a grace period, in case their writer is still
busy). Two writers of a key write two directories (``<writer>`` is unique
per write) and each its manifest; the last manifest wins and names a
complete directory, so both succeed and a reader never mixes them. A
deleted entry loses its manifest first, then its objects.

Credentials come only from the filesystem library's standard sources
(environment, its config files, instance roles): a URL with a user or a
password in it is refused, and nothing but the URL is kept, pickled or
printed.
"""

from __future__ import annotations

import json
import time
import uuid
from typing import Any, Iterator, Mapping
from urllib.parse import urlsplit


from ._zarr_store import PackedZarrStore
from .errors import CacheError, CorruptEntry, InputError
from .hashing import is_digest
from .store import EntryInfo, check_key

__all__ = ["ObjectStore", "is_url"]

FORMAT = 1
MANIFEST = "manifest.json"
_GRACE_S = 3600.0  # objects without a manifest younger than this may belong to a writer still busy


def is_url(cache: str) -> bool:
    """Whether ``cache`` names an object store (``scheme://...``) rather than a local directory
    (a path, or a ``file://`` URL of one)."""
    return "://" in cache and not cache.startswith("file://")


def check_url(url: str) -> str:
    """The URL without a trailing slash; refuses one that carries credentials."""
    parts = urlsplit(url)
    if parts.username or parts.password:
        raise InputError(
            "a cache URL must not hold credentials: give them the way the storage library reads them "
            "(environment variables, its config file, an instance role)",
            field="cache", file=f"{parts.scheme}://{parts.hostname or ''}{parts.path}",
        )
    return url.rstrip("/")


class ObjectStore(PackedZarrStore):
    """A cache at a URL fsspec opens (``s3://bucket/prefix``, ``memory://name``...)."""

    def __init__(self, url: str, *, read_only: bool = False) -> None:
        import fsspec

        self.url = check_url(url)
        self.read_only = read_only
        try:
            self.fs, self.root = fsspec.core.url_to_fs(self.url)
        except (ImportError, ValueError) as exc:
            raise InputError(f"cannot open the cache URL: {exc}", field="cache", file=self.url) from None

    def __reduce__(self):
        return (ObjectStore, (self.url,), {"read_only": self.read_only})

    def __setstate__(self, state: Mapping[str, Any]) -> None:
        self.read_only = bool(state.get("read_only"))

    def _entry(self, key: str) -> str:
        check_key(key)
        return f"{self.root}/entries/{key[:2]}/{key}"

    def _zarr(self, path: str, *, read_only: bool):
        from zarr.storage import FsspecStore

        return FsspecStore.from_url(f"{self.fs.unstrip_protocol(path)}", read_only=read_only)

    def _error(self, exc: Exception, doing: str) -> CacheError:
        return CacheError(f"{type(exc).__name__} while {doing}: {exc}", path=self.url)

    def lookup(self, key: str) -> EntryInfo | None:
        return self._read_info(key)

    def _read_info(self, key: str) -> EntryInfo | None:
        path = f"{self._entry(key)}/{MANIFEST}"
        try:
            text = self.fs.cat_file(path)
        except FileNotFoundError:
            return None
        except OSError as exc:
            raise self._error(exc, f"reading entry {key}") from None
        try:
            meta = json.loads(text)
            if meta.get("format") != FORMAT:
                raise CorruptEntry(key, f"it is in object-store format {meta.get('format')} of another dagpipe; 'dagpipe cache gc' removes it")
            if meta["key"] != key:
                raise ValueError("key mismatch")
            outputs, provenance, files = meta["outputs"], meta["provenance"], meta["files"]
            str(meta["writer"])
        except (ValueError, KeyError, TypeError) as exc:
            raise CorruptEntry(key, f"broken manifest ({exc})") from None
        return EntryInfo(key, outputs, {**provenance, "writer": meta["writer"]}, None, int(sum(files.values())))

    def _array_store(self, info: EntryInfo, output: str) -> Any:
        return self._zarr(f"{self._entry(info.key)}/{info.provenance['writer']}/{output}", read_only=True)

    def save(self, key: str, outputs: Mapping[str, Any], provenance: Mapping[str, Any]) -> EntryInfo:
        import zarr

        self._check_writable(f"store entry {key}")
        entry = self._entry(key)
        created = self.lookup(key) is None
        writer = f"w-{uuid.uuid4().hex}"
        try:
            group = zarr.open_group(store=self._zarr(f"{entry}/{writer}", read_only=False), mode="w")
            records = self._write_outputs(group, outputs)
            files = {info["name"].removeprefix(f"{entry}/"): int(info["size"]) for info in self.fs.find(f"{entry}/{writer}", detail=True).values()}
            manifest = {"format": FORMAT, "key": key, "writer": writer, "outputs": records, "provenance": dict(provenance),
                        "files": files, "written_at": time.time()}
            self.fs.pipe_file(f"{entry}/{MANIFEST}", json.dumps(manifest).encode())  # the commit
        except OSError as exc:
            raise self._error(exc, f"storing entry {key}") from None
        info = self.lookup(key)
        if info is None:
            raise CacheError(f"entry {key} vanished right after it was stored", path=self.url)
        return EntryInfo(info.key, info.outputs, info.provenance, None, info.nbytes, created)

    def delete(self, key: str) -> None:
        self._check_writable(f"delete entry {key}")
        entry = self._entry(key)
        try:
            self.fs.rm_file(f"{entry}/{MANIFEST}")  # invisible first
        except FileNotFoundError:
            pass
        except OSError as exc:
            raise self._error(exc, f"deleting entry {key}") from None
        try:
            self.fs.rm(entry, recursive=True)
        except FileNotFoundError:
            pass

    def entries(self) -> Iterator[EntryInfo]:
        try:
            manifests = [p for p in self.fs.find(f"{self.root}/entries") if p.endswith(f"/{MANIFEST}")]
        except FileNotFoundError:
            return
        for path in sorted(manifests):
            key = path.rsplit("/", 2)[-2]
            if not is_digest(key):
                continue
            try:
                info = self.lookup(key)
            except CorruptEntry as exc:
                info = EntryInfo(key, {}, {**exc.provenance, "corrupt": exc.reason}, None, 0)
            if info is not None:
                yield info

    def stale_writes(self, older_than_s: float = _GRACE_S) -> list[str]:
        """Writer directories no manifest names, older than ``older_than_s`` (their writer died or lost the race)."""
        now, stale = time.time(), []
        try:
            listed = self.fs.find(f"{self.root}/entries", detail=True)
        except FileNotFoundError:
            return []
        named: dict[str, str] = {}
        for path in listed:
            if path.endswith(f"/{MANIFEST}"):
                try:
                    named[path.rsplit("/", 1)[0]] = json.loads(self.fs.cat_file(path))["writer"]
                except (OSError, ValueError, KeyError, TypeError):
                    pass
        seen: set[str] = set()
        for path, info in listed.items():
            parts = path.removeprefix(f"{self.root}/entries/").split("/")
            if len(parts) < 4 or not parts[2].startswith("w-"):
                continue
            entry, writer = f"{self.root}/entries/{parts[0]}/{parts[1]}", parts[2]
            if named.get(entry) == writer or f"{entry}/{writer}" in seen:
                continue
            modified = info.get("LastModified") or info.get("mtime") or info.get("created")
            age = now - (modified.timestamp() if hasattr(modified, "timestamp") else float(modified or now))
            if age >= older_than_s:
                seen.add(f"{entry}/{writer}")
                stale.append(f"{entry}/{writer}")
        return stale

    def gc(self, *, max_age_s: float | None = None, max_bytes: int | None = None, partial_age_s: float = _GRACE_S) -> tuple[list[EntryInfo], int]:
        """Remove the writes no manifest names once older than ``partial_age_s``, entries written more than
        ``max_age_s`` ago, then the oldest until the total fits ``max_bytes``. An object store keeps no
        time of last use, so age is the time since the entry was written; an entry younger than
        ``partial_age_s`` is never removed, so a run that has just written or found it can read it.
        Returns the removed entries and the bytes freed."""
        self._check_writable("collect garbage")
        freed = 0
        for path in self.stale_writes(partial_age_s):
            try:
                freed += sum(int(i["size"]) for i in self.fs.find(path, detail=True).values())
                self.fs.rm(path, recursive=True)
            except FileNotFoundError:
                pass
        now = time.time()
        dated = []
        for info in self.entries():
            try:
                written = float(json.loads(self.fs.cat_file(f"{self._entry(info.key)}/{MANIFEST}"))["written_at"])
            except (OSError, ValueError, KeyError, TypeError):
                written = 0.0  # a manifest without its time: as old as can be
            dated.append((written, info))
        dated.sort(key=lambda pair: pair[0])
        removed: list[EntryInfo] = []
        keep = []
        for written, info in dated:
            if now - written < partial_age_s:
                keep.append((written, info))
            elif max_age_s is not None and now - written > max_age_s:
                removed.append(info)
            else:
                keep.append((written, info))
        if max_bytes is not None:
            total = sum(info.nbytes for _, info in keep)
            for written, info in list(keep):
                if total <= max_bytes:
                    break
                if now - written < partial_age_s:
                    continue
                keep.remove((written, info))
                removed.append(info)
                total -= info.nbytes
        for info in removed:
            self.delete(info.key)
            freed += info.nbytes
        return removed, freed
