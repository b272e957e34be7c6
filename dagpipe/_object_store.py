"""The cache on object storage (S3, GCS, Azure, MinIO, ``memory://``, ``file://``): zarr v3 through fsspec.

Object stores have no rename and no listing worth relying on, so an entry is
committed by the one object written last::

    <prefix>/entries/<k[:2]>/<key>/<writer>/       a zarr group: one packed uint8 array per output
                                                   (as the local store's), written first
    <prefix>/entries/<k[:2]>/<key>/manifest.json   written last: format, key, the writer's directory,
                                                   outputs (layout, digest, where each array lies),
                                                   provenance, the size of every object, the time

An entry exists when its manifest does; a lookup reads the manifest and
the group metadata of the directory it names (two small requests), a load
only the objects it names, and checks each output's content digest, so a
writer killed at any point leaves nothing a reader accepts (objects
without a manifest are invisible, and removed by ``gc`` once older than a
grace period, in case their writer is still busy). Two writers of a key
write two directories (``<writer>`` is unique per write) and each its
manifest; the last manifest wins and names a complete directory, so both
succeed and a reader never mixes them. A deleted entry is retired: its
manifest goes and a dated marker names its objects, which ``gc`` removes
only after the grace period, so a run that found the entry before can
still read it. A failure of the storage itself (a network, a throttled
service) is an error to retry, never read as damage: nothing is deleted
because of it.

Credentials come only from the filesystem library's standard sources
(environment, its config files, instance roles): a URL with a user or a
password in it is refused, and nothing but the URL is kept, pickled or
printed.
"""

from __future__ import annotations

import json
import os
import stat
import time
import uuid
from pathlib import Path
from typing import Any, Iterator, Mapping
from urllib.parse import urlsplit


from ._zarr_store import PackedZarrStore, is_transient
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
    return "://" in cache and not cache.lower().startswith("file://")


def cache_location(cache: "str | os.PathLike[str] | None") -> tuple[str | None, str | None]:
    """``(url, None)`` for an object store, ``(None, directory)`` for a local cache: ``cache``, else
    ``$DAGPIPE_CACHE``, else ``./cache``; a ``file://`` URL is its directory."""
    text = os.fspath(cache) if cache is not None else os.environ.get("DAGPIPE_CACHE") or "cache"
    if is_url(text):
        return text, None
    directory = local_path(text) if text.lower().startswith("file://") else text
    _check_under_folders(directory)
    return None, directory


def _check_under_folders(directory: str) -> None:
    """Refuse a cache directory whose nearest existing ancestor (or itself) is not a folder, before anything
    runs: every write would fail, and only after the first stage had computed."""
    path = Path(directory)
    for place in (path, *path.parents):
        try:
            info = place.stat()
        except (FileNotFoundError, NotADirectoryError):  # not there, or under a file: look further up
            continue
        except OSError:
            return  # unreadable or a NUL in the name: the store says what is wrong when it opens
        if not stat.S_ISDIR(info.st_mode):
            where = "is" if place == path else f"lies under {place}, which is"
            raise InputError(f"the cache directory {where} a file, not a folder: point --cache at a folder", field="cache", file=directory)
        return


def local_path(url: str) -> str:
    """The directory of a ``file://`` URL: ``file:///abs/path`` or ``file://localhost/abs/path`` only."""
    from urllib.parse import unquote

    parts = urlsplit(url)
    if parts.username or parts.password:
        shown = f"file://***@{parts.hostname or ''}{parts.path}"
        raise InputError("a cache URL must not hold credentials, and a file:// URL names a local directory: file:///path/to/cache",
                         field="cache", file=shown)
    if parts.netloc not in ("", "localhost") or not parts.path.startswith("/") or parts.query or parts.fragment:
        raise InputError("a file:// cache URL names an absolute directory: file:///path/to/cache", field="cache", file=url)
    return unquote(parts.path)


def check_url(url: str) -> str:
    """The URL as the store keeps it (the scheme in lower case, no trailing slash); refuses one that carries
    credentials, a query or a fragment, or has no bucket (or name, for memory://)."""
    parts = urlsplit(url)
    shown = f"{parts.scheme}://{parts.hostname or ''}{parts.path}"
    if parts.username or parts.password:
        raise InputError(
            "a cache URL must not hold credentials: give them the way the storage library reads them "
            "(environment variables, its config file, an instance role)",
            field="cache", file=shown,
        )
    if parts.query or parts.fragment:
        raise InputError("a cache URL is scheme://bucket/prefix, without '?' or '#'", field="cache", file=shown)
    if not (parts.netloc or parts.path.strip("/")):
        raise InputError(f"the cache URL names no {'name' if parts.scheme.lower() == 'memory' else 'bucket'} (an empty variable?)",
                         field="cache", file=url)
    if not parts.netloc and parts.scheme.lower() != "memory":
        raise InputError(f"the cache URL has no bucket right after {parts.scheme}:// (a third '/'?): {parts.scheme}://BUCKET/prefix",
                         field="cache", file=url)
    return f"{parts.scheme.lower()}://{parts.netloc}{parts.path.rstrip('/')}"


_ENDPOINT_TIMEOUT_S = 3.0


class ObjectStore(PackedZarrStore):
    """A cache at a URL fsspec opens (``s3://bucket/prefix``, ``memory://name``...)."""

    def __init__(self, url: str, *, read_only: bool = False) -> None:
        import fsspec

        self.url = check_url(url)
        self.read_only = read_only
        self._bucket_checked = urlsplit(self.url).scheme in ("memory",)  # buckets are made by their owners, not here
        try:
            self.fs, self.root = fsspec.core.url_to_fs(self.url)
        except (ImportError, ValueError) as exc:
            raise InputError(f"cannot open the cache URL: {exc}", field="cache", file=self.url) from None

    def __reduce__(self):
        return (ObjectStore, (self.url,), {"read_only": self.read_only})

    def __setstate__(self, state: Mapping[str, Any]) -> None:
        self.read_only = bool(state.get("read_only"))

    def _call(self, doing: str, fn: Any, *args: Any, **kwargs: Any) -> Any:
        """A filesystem call; a missing bucket, a network or a service that fails becomes one clear error
        (a missing object stays FileNotFoundError, for the caller to read as a miss)."""
        if not self._bucket_checked:
            self._check_endpoint()
            bucket = self.root.split("/", 1)[0]
            try:
                found = self.fs.exists(bucket)
            except Exception as exc:  # noqa: BLE001 - botocore, aiohttp and OSError all mean the same here
                raise self._error(exc, f"opening the cache at {self.url}") from None
            if not found:
                raise CacheError(f"the bucket '{bucket}' does not exist (or these credentials cannot see it)", path=self.url)
            self._bucket_checked = True
        try:
            return fn(*args, **kwargs)
        except FileNotFoundError:
            raise
        except Exception as exc:  # noqa: BLE001
            if is_transient(exc) or isinstance(exc, PermissionError):
                raise self._error(exc, doing) from None
            raise

    def _check_endpoint(self) -> None:
        """An S3 endpoint given by the environment (a MinIO or test server) that does not answer is said at once:
        the client would retry for seconds and then report the bucket missing."""
        import socket

        endpoint = os.environ.get("AWS_ENDPOINT_URL_S3") or os.environ.get("AWS_ENDPOINT_URL")
        if urlsplit(self.url).scheme.lower() not in ("s3", "s3a") or not endpoint:
            return
        parts = urlsplit(endpoint)
        try:
            port = parts.port or (443 if parts.scheme == "https" else 80)
        except ValueError:
            return  # the client says what is wrong with it
        if not parts.hostname:
            return
        try:
            socket.create_connection((parts.hostname, port), timeout=_ENDPOINT_TIMEOUT_S).close()
        except OSError as exc:
            raise CacheError(
                f"the object store's endpoint {parts.scheme}://{parts.hostname}:{port} (AWS_ENDPOINT_URL) does not answer "
                f"({exc.strerror or exc}): is the service running, and is the address right?", path=self.url,
            ) from None

    def _entry(self, key: str) -> str:
        check_key(key)
        return f"{self.root}/entries/{key[:2]}/{key}"

    def _zarr(self, path: str, *, read_only: bool):
        from zarr.storage import FsspecStore

        return FsspecStore.from_url(f"{self.fs.unstrip_protocol(path)}", read_only=read_only)

    def _error(self, exc: Exception, doing: str) -> CacheError:
        # the library's message, not a signed request: botocore's errors name the operation, never the keys
        return CacheError(f"{type(exc).__name__} while {doing}: {str(exc).splitlines()[0][:300]}", path=self.url)

    def lookup(self, key: str) -> EntryInfo | None:
        return self._read_info(key)

    def _read_info(self, key: str) -> EntryInfo | None:
        path = f"{self._entry(key)}/{MANIFEST}"
        try:
            text = self._call(f"reading entry {key}", self.fs.cat_file, path)
        except FileNotFoundError:
            return None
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
        # the objects the manifest names are there: one small GET of the writer's group metadata (never a
        # listing or an existence check, which a filesystem may answer from a stale cache)
        try:
            self._call(f"reading entry {key}", self.fs.cat_file, f"{self._entry(key)}/{meta['writer']}/zarr.json")
        except FileNotFoundError:
            raise CorruptEntry(key, "its manifest names objects that are missing", provenance) from None
        return EntryInfo(key, outputs, {**provenance, "writer": meta["writer"]}, None, int(sum(files.values())))

    def _array_store(self, info: EntryInfo, output: str) -> Any:
        return self._zarr(f"{self._entry(info.key)}/{info.provenance['writer']}/{output}", read_only=True)

    def save(self, key: str, outputs: Mapping[str, Any], provenance: Mapping[str, Any]) -> EntryInfo:
        import zarr

        self._check_writable(f"store entry {key}")
        entry = self._entry(key)
        try:
            created = self.lookup(key) is None
        except CorruptEntry:
            created = True  # the new manifest replaces the damaged one
        writer = f"w-{uuid.uuid4().hex}"
        try:
            group = zarr.open_group(store=self._zarr(f"{entry}/{writer}", read_only=False), mode="w")
            records = self._write_outputs(group, outputs)
            files = {info["name"].removeprefix(f"{entry}/"): int(info["size"]) for info in self.fs.find(f"{entry}/{writer}", detail=True).values()}
            manifest = {"format": FORMAT, "key": key, "writer": writer, "outputs": records, "provenance": dict(provenance),
                        "files": files, "written_at": time.time()}
            self._call(f"storing entry {key}", self.fs.pipe_file, f"{entry}/{MANIFEST}", json.dumps(manifest).encode())  # the commit
        except Exception as exc:  # noqa: BLE001
            if isinstance(exc, (CacheError, InputError)):
                raise
            if is_transient(exc) or isinstance(exc, (OSError, PermissionError)):
                raise self._error(exc, f"storing entry {key}") from None
            raise
        info = self.lookup(key)
        if info is None:
            raise CacheError(f"entry {key} vanished right after it was stored", path=self.url)
        return EntryInfo(info.key, info.outputs, info.provenance, None, info.nbytes, created)

    def delete(self, key: str) -> None:
        """Retire the entry: its manifest goes (no new reader finds it) and a dated marker names its objects,
        which ``gc`` removes once the grace period has passed: a run that read the manifest before can
        still read them."""
        self._check_writable(f"delete entry {key}")
        entry = self._entry(key)
        try:
            meta = json.loads(self._call(f"deleting entry {key}", self.fs.cat_file, f"{entry}/{MANIFEST}"))
            writer = str(meta["writer"])
        except FileNotFoundError:
            return
        except (ValueError, KeyError, TypeError):
            writer = ""
        if writer:
            self._call(f"deleting entry {key}", self.fs.pipe_file, f"{entry}/retired-{writer}.json", json.dumps({"retired_at": time.time()}).encode())
        try:
            self._call(f"deleting entry {key}", self.fs.rm_file, f"{entry}/{MANIFEST}")
        except FileNotFoundError:
            pass

    def entries(self) -> Iterator[EntryInfo]:
        try:
            manifests = [p for p in self._call("listing the cache", self.fs.find, f"{self.root}/entries") if p.endswith(f"/{MANIFEST}")]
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
        """Writer directories no manifest names (their writer died, lost the race, or the entry was retired),
        unchanged for ``older_than_s`` (a retired one counted from its retirement). An entry whose
        manifest cannot be read is left whole."""
        now, stale = time.time(), []
        try:
            listed = self._call("listing the cache", self.fs.find, f"{self.root}/entries", detail=True)
        except FileNotFoundError:
            return []
        named: dict[str, str] = {}
        unreadable: set[str] = set()
        retired: dict[str, float] = {}
        for path in listed:
            entry, _, name = path.rpartition("/")
            if name == MANIFEST:
                try:
                    named[entry] = json.loads(self._call("listing the cache", self.fs.cat_file, path))["writer"]
                except FileNotFoundError:
                    pass
                except (ValueError, KeyError, TypeError, CacheError):
                    unreadable.add(entry)
            elif name.startswith("retired-") and name.endswith(".json"):
                try:
                    retired[f"{entry}/{name[len('retired-'):-len('.json')]}"] = float(json.loads(self._call("listing the cache", self.fs.cat_file, path))["retired_at"])
                except (FileNotFoundError, ValueError, KeyError, TypeError, CacheError):
                    retired[f"{entry}/{name[len('retired-'):-len('.json')]}"] = now  # unreadable marker: wait a whole grace period
        newest: dict[str, float] = {}
        for path, info in listed.items():
            parts = path.removeprefix(f"{self.root}/entries/").split("/")
            if len(parts) < 4 or not parts[2].startswith("w-"):
                continue
            entry, writer = f"{self.root}/entries/{parts[0]}/{parts[1]}", parts[2]
            if entry in unreadable or named.get(entry) == writer:
                continue
            modified = info.get("LastModified") or info.get("mtime") or info.get("created")
            stamp = modified.timestamp() if hasattr(modified, "timestamp") else float(modified or now)
            key = f"{entry}/{writer}"
            newest[key] = max(newest.get(key, 0.0), retired.get(key, stamp), stamp)
        stale = [path for path, stamp in sorted(newest.items()) if now - stamp >= older_than_s]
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
            entry, _, writer = path.rpartition("/")
            try:
                freed += sum(int(i["size"]) for i in self._call("collecting garbage", self.fs.find, path, detail=True).values())
                self._call("collecting garbage", self.fs.rm, path, recursive=True)
                self._call("collecting garbage", self.fs.rm_file, f"{entry}/retired-{writer}.json")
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
            self.delete(info.key)  # retired now, its objects collected by a gc after the grace period
            freed += info.nbytes
        return removed, freed
