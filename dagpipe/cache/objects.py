"""The cache on object storage (S3, GCS, Azure, MinIO, ``memory://``): zarr v3 through obstore.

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
manifest; the last manifest wins and names a complete directory, so the
manifest is written create-if-absent (a conditional PUT, ``If-None-Match``),
so the first writer's entry stands, one a reader may already hold is never
replaced under it, and the loser removes its own objects; where the service
has no conditional PUT the last manifest wins (it names a complete
directory). Either way both writers succeed and a reader never mixes them. A deleted entry is retired: its
manifest goes and a dated marker names its objects, which ``gc`` removes
only after the grace period, so a run that found the entry before can
still read it. A failure of the storage itself (a network, a throttled
service) is an error to retry, never read as damage: nothing is deleted
because of it.

The client is obstore (Rust's ``object_store``: no botocore, its own
retries and connection pool). Credentials come only from its standard
sources (environment, config files, instance roles): a URL with a user or a
password in it is refused, and nothing but the URL is kept, pickled or
printed.
"""

from __future__ import annotations

import json
import os
import time
import uuid
from datetime import timedelta
from typing import Any, Callable, Iterable, Iterator, Mapping
from urllib.parse import urlsplit

from dagpipe.cache.local import PackedZarrStore
from dagpipe.cache.store import EntryInfo, check_key
from dagpipe.errors import CacheError, CorruptEntry, InputError
from dagpipe.model.hashing import is_digest

__all__ = ["ObjectStore", "check_url"]

FORMAT = 1
MANIFEST = "manifest.json"
_GRACE_S = 3600.0  # objects without a manifest younger than this may belong to a writer still busy


def check_url(url: str) -> str:
    """The URL as the store keeps it (the scheme in lower case, no trailing slash); refuses one that carries
    credentials, a query or a fragment, or has no bucket (or name, for memory://)."""
    parts = urlsplit(url)
    shown = f"{parts.scheme}://{parts.hostname or ''}{parts.path}"
    if parts.username or parts.password:
        raise InputError(
            "a cache URL must not hold credentials: give them the way the storage library reads them "
            "(environment variables, its config file, an instance role)",
            field="cache",
            file=shown,
        )
    if parts.query or parts.fragment:
        raise InputError("a cache URL is scheme://bucket/prefix, without '?' or '#'", field="cache", file=shown)
    if not (parts.netloc or parts.path.strip("/")):
        raise InputError(
            f"the cache URL names no {'name' if parts.scheme.lower() == 'memory' else 'bucket'} (an empty variable?)",
            field="cache",
            file=url,
        )
    if not parts.netloc and parts.scheme.lower() != "memory":
        raise InputError(
            f"the cache URL has no bucket right after {parts.scheme}:// (a third '/'?): {parts.scheme}://BUCKET/prefix",
            field="cache",
            file=url,
        )
    return f"{parts.scheme.lower()}://{parts.netloc}{parts.path.rstrip('/')}"


_ENDPOINT_TIMEOUT_S = 3.0
_UPLOADS = 8  # objects of one entry sent at once
_MEMORY: dict[str, Any] = {}  # memory:// stores by URL: one per process, shared by every ObjectStore of it


def _client(url: str) -> Any:
    """The obstore store of a cache URL (its prefix the URL's path)."""
    from obstore.store import MemoryStore, from_url  # lazy, for start-up: obstore

    scheme = urlsplit(url).scheme
    if scheme == "memory":
        if url not in _MEMORY:
            _MEMORY[url] = MemoryStore()
        return _MEMORY[url]
    options: dict[str, Any] = {"connect_timeout": timedelta(seconds=_ENDPOINT_TIMEOUT_S)}
    endpoint = os.environ.get("AWS_ENDPOINT_URL_S3") or os.environ.get("AWS_ENDPOINT_URL") or ""
    if scheme in ("s3", "s3a") and endpoint.lower().startswith("http://"):
        options["allow_http"] = True  # the user named a plain-HTTP endpoint (a MinIO or test server) on purpose
    retries: Any = {"max_retries": 4, "retry_timeout": timedelta(seconds=30)}
    return from_url(url, client_options=options, retry_config=retries)  # type: ignore[call-overload]  # one call for every scheme


class ObjectStore(PackedZarrStore):
    """A cache at a URL obstore opens (``s3://bucket/prefix``, ``gs://``, ``az://``, ``memory://name``)."""

    def __init__(self, url: str, *, read_only: bool = False) -> None:
        self.url = check_url(url)
        self.read_only = read_only
        self._bucket_checked = urlsplit(self.url).scheme in ("memory",)  # buckets are made by their owners, not here
        self._conditional = True  # until the service says it has no conditional PUT
        self._reader: Any = None
        try:
            self.store = _client(self.url)
        except Exception as exc:  # noqa: BLE001 - obstore says ValueError or its own error for a URL it cannot open
            raise InputError(f"cannot open the cache URL: {str(exc).splitlines()[0][:300]}", field="cache", file=self.url) from None

    def __reduce__(self) -> tuple[Any, ...]:
        return (ObjectStore, (self.url,), {"read_only": self.read_only})

    def __setstate__(self, state: Mapping[str, Any]) -> None:
        self.read_only = bool(state.get("read_only"))

    def _call(self, doing: str, fn: Any, *args: Any, **kwargs: Any) -> Any:
        """A storage call; a missing bucket, a network or a service that fails becomes one clear error
        (a missing object stays FileNotFoundError, for the caller to read as a miss; a conditional PUT
        that finds the object, or a service without one, stays as obstore says it)."""
        from obstore.exceptions import AlreadyExistsError, BaseError, NotSupportedError  # lazy, for start-up: obstore

        if not self._bucket_checked:
            self._check_bucket()
        try:
            return fn(*args, **kwargs)
        except (FileNotFoundError, AlreadyExistsError, NotSupportedError, NotImplementedError):
            raise
        except (BaseError, OSError) as exc:
            raise self._error(exc, doing) from None

    def _check_bucket(self) -> None:
        import obstore  # lazy, for start-up: obstore

        self._check_endpoint()
        bucket = urlsplit(self.url).netloc
        try:
            next(iter(obstore.list(self.store, "entries/", chunk_size=1)), None)
        except Exception as exc:  # noqa: BLE001 - obstore's errors, a reset connection: all mean the cache cannot be opened
            if "NoSuchBucket" in str(exc) or "ContainerNotFound" in str(exc) or isinstance(exc, FileNotFoundError):
                raise CacheError(f"the bucket '{bucket}' does not exist (or these credentials cannot see it)", path=self.url) from None
            raise self._error(exc, f"opening the cache at {self.url}") from None
        self._bucket_checked = True

    def _check_endpoint(self) -> None:
        """An S3 endpoint given by the environment (a MinIO or test server) that does not answer is said at once:
        the client would retry for seconds and then report the bucket missing."""
        import socket  # lazy, for start-up: socket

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
                f"({exc.strerror or exc}): is the service running, and is the address right?",
                path=self.url,
            ) from None

    def _error(self, exc: Exception, doing: str) -> CacheError:
        # the library's first line, not a signed request: obstore's errors name the operation and the path, never the keys
        return CacheError(f"{type(exc).__name__} while {doing}: {str(exc).splitlines()[0][:300]}", path=self.url)

    # the few requests the protocol makes, each through _call
    def _get(self, doing: str, path: str) -> bytes:
        import obstore  # lazy, for start-up: obstore

        return bytes(self._call(doing, lambda: obstore.get(self.store, path).bytes()))

    def _put(self, doing: str, path: str, data: bytes, *, create: bool = False) -> None:
        import obstore  # lazy, for start-up: obstore

        self._call(doing, obstore.put, self.store, path, data, mode="create" if create else "overwrite", use_multipart=False)

    def _list(self, doing: str, prefix: str) -> list[dict[str, Any]]:
        import obstore  # lazy, for start-up: obstore

        return [meta for batch in self._call(doing, obstore.list, self.store, prefix) for meta in batch]

    def _remove(self, doing: str, paths: list[str]) -> None:
        import obstore  # lazy, for start-up: obstore

        if paths:
            self._call(doing, obstore.delete, self.store, paths)

    # objects beside the entries (the run records, :mod:`dagpipe.cache.runs`), under names of their own
    def put_object(self, doing: str, name: str, data: bytes) -> None:
        """Create object ``name`` (refused where one of that name exists: such objects are written once)."""
        self._check_writable(doing)
        self._put(doing, name, data, create=True)

    def get_object(self, doing: str, name: str) -> bytes:
        return self._get(doing, name)

    def object_names(self, doing: str, prefix: str) -> list[str]:
        return [str(meta["path"]) for meta in self._list(doing, prefix)]

    def _entry(self, key: str) -> str:
        check_key(key)
        return f"entries/{key[:2]}/{key}"

    def lookup(self, key: str) -> EntryInfo | None:
        return self._read_info(key)

    def _read_info(self, key: str) -> EntryInfo | None:
        try:
            text = self._get(f"reading entry {key}", f"{self._entry(key)}/{MANIFEST}")
        except FileNotFoundError:
            return None
        meta = self._parse_manifest(key, text)
        # the objects the manifest names are there: one small GET of the writer's group metadata (never a
        # listing, which a service may answer from a stale index)
        try:
            self._get(f"reading entry {key}", f"{self._entry(key)}/{meta['writer']}/zarr.json")
        except FileNotFoundError:
            raise CorruptEntry(key, "its manifest names objects that are missing", meta["provenance"]) from None
        return self._info(meta)

    @staticmethod
    def _parse_manifest(key: str, text: bytes) -> dict[str, Any]:
        try:
            meta = json.loads(text)
            if meta.get("format") != FORMAT:
                raise CorruptEntry(
                    key, f"it is in object-store format {meta.get('format')} of another dagpipe; 'dagpipe cache gc' removes it"
                )
            if meta["key"] != key:
                raise ValueError("key mismatch")
            meta["outputs"], meta["provenance"], meta["files"]
            str(meta["writer"])
        except (ValueError, KeyError, TypeError, AttributeError) as exc:
            raise CorruptEntry(key, f"broken manifest ({exc})") from None
        return dict(meta)

    @staticmethod
    def _info(meta: Mapping[str, Any], created: bool = False) -> EntryInfo:
        provenance = {**meta["provenance"], "writer": meta["writer"]}
        return EntryInfo(meta["key"], meta["outputs"], provenance, None, int(sum(meta["files"].values())), created)

    def _array_store(self, info: EntryInfo, output: str) -> Any:
        from zarr.storage import ObjectStore as ZarrObjectStore  # lazy, for start-up: zarr
        from zarr.storage import StorePath

        if self._reader is None:
            self._reader = ZarrObjectStore(self.store, read_only=True)
        return StorePath(self._reader, f"{self._entry(info.key)}/{info.provenance['writer']}/{output}")

    def save(self, key: str, outputs: Mapping[str, Any], provenance: Mapping[str, Any]) -> EntryInfo:
        import obstore  # lazy, for start-up: zarr, obstore
        import zarr
        from obstore.store import MemoryStore
        from zarr.storage import ObjectStore as ZarrObjectStore

        self._check_writable(f"store entry {key}")
        entry, writer = self._entry(key), f"w-{uuid.uuid4().hex}"
        # zarr encodes the group in memory, rooted at the writer's directory (zarr writes metadata for every
        # ancestor of a group's path: here there are none), and its objects are sent as they are
        staging = MemoryStore()
        records = self._write_outputs(zarr.open_group(store=ZarrObjectStore(staging), mode="w"), outputs)

        objects = {meta["path"]: bytes(obstore.get(staging, meta["path"]).bytes()) for batch in obstore.list(staging) for meta in batch}
        files = {f"{writer}/{path}": len(data) for path, data in objects.items()}
        self._upload(key, {f"{entry}/{writer}/{path}": data for path, data in objects.items()})
        manifest = {
            "format": FORMAT,
            "key": key,
            "writer": writer,
            "outputs": records,
            "provenance": dict(provenance),
            "files": files,
            "written_at": time.time(),
        }
        return self._commit(key, manifest)

    def _upload(self, key: str, objects: Mapping[str, bytes]) -> None:
        from concurrent.futures import ThreadPoolExecutor  # lazy, for start-up: concurrent.futures

        if len(objects) <= 1:
            for path, data in objects.items():
                self._put(f"storing entry {key}", path, data)
            return
        with ThreadPoolExecutor(min(_UPLOADS, len(objects))) as pool:  # obstore lets go of the GIL while a request is out
            for done in [pool.submit(self._put, f"storing entry {key}", path, data) for path, data in objects.items()]:
                done.result()

    def _commit(self, key: str, manifest: dict[str, Any]) -> EntryInfo:
        """Write the manifest: create-if-absent where the service can, else last writer wins."""
        from obstore.exceptions import AlreadyExistsError, NotSupportedError  # lazy, for start-up: obstore

        path, data, doing = f"{self._entry(key)}/{MANIFEST}", json.dumps(manifest).encode(), f"storing entry {key}"
        if self._conditional:
            try:
                self._put(doing, path, data, create=True)
                return self._info(manifest, created=True)
            except AlreadyExistsError:
                try:
                    standing = self.lookup(key)
                except CorruptEntry:
                    standing = None  # a damaged manifest: ours replaces it
                if standing is not None:  # another writer committed first: its entry stands, our objects go
                    self._remove(doing, [f"{self._entry(key)}/{p}" for p in manifest["files"]])
                    return EntryInfo(standing.key, standing.outputs, standing.provenance, None, standing.nbytes, False)
                created = True
            except (NotSupportedError, NotImplementedError):
                self._conditional = False  # the service has no conditional PUT: today's protocol, for this store
        if not self._conditional:
            try:
                created = self.lookup(key) is None
            except CorruptEntry:
                created = True
        self._put(doing, path, data)
        return self._info(manifest, created=created)

    def delete(self, key: str) -> None:
        """Retire the entry: its manifest goes (no new reader finds it) and a dated marker names its objects,
        which ``gc`` removes once the grace period has passed: a run that read the manifest before can
        still read them."""
        self._check_writable(f"delete entry {key}")
        entry, doing = self._entry(key), f"deleting entry {key}"
        try:
            writer = str(json.loads(self._get(doing, f"{entry}/{MANIFEST}"))["writer"])
        except FileNotFoundError:
            return
        except (ValueError, KeyError, TypeError):
            writer = ""
        if writer:
            self._put(doing, f"{entry}/retired-{writer}.json", json.dumps({"retired_at": time.time()}).encode())
        self._remove(doing, [f"{entry}/{MANIFEST}"])

    def entries(self) -> Iterator[EntryInfo]:
        manifests = sorted(m["path"] for m in self._list("listing the cache", "entries") if m["path"].endswith(f"/{MANIFEST}"))
        for path in manifests:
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
        now = time.time()
        listed = self._list("listing the cache", "entries")
        named: dict[str, str] = {}
        unreadable: set[str] = set()
        retired: dict[str, float] = {}
        for meta in listed:
            entry, _, name = meta["path"].rpartition("/")
            if name == MANIFEST:
                try:
                    named[entry] = json.loads(self._get("listing the cache", meta["path"]))["writer"]
                except FileNotFoundError:
                    pass
                except (ValueError, KeyError, TypeError, CacheError):
                    unreadable.add(entry)
            elif name.startswith("retired-") and name.endswith(".json"):
                writer_dir = f"{entry}/{name[len('retired-') : -len('.json')]}"
                try:
                    retired[writer_dir] = float(json.loads(self._get("listing the cache", meta["path"]))["retired_at"])
                except (FileNotFoundError, ValueError, KeyError, TypeError, CacheError):
                    retired[writer_dir] = now  # unreadable marker: wait a whole grace period
        newest: dict[str, float] = {}
        for meta in listed:
            parts = meta["path"].split("/")
            if len(parts) < 5 or not parts[3].startswith("w-"):
                continue
            entry, writer = "/".join(parts[:3]), parts[3]
            if entry in unreadable or named.get(entry) == writer:
                continue
            stamp = meta["last_modified"].timestamp()
            place = f"{entry}/{writer}"
            newest[place] = max(newest.get(place, 0.0), retired.get(place, stamp), stamp)
        return [path for path, stamp in sorted(newest.items()) if now - stamp >= older_than_s]

    def gc(
        self,
        *,
        max_age_s: float | None = None,
        max_bytes: int | None = None,
        partial_age_s: float = _GRACE_S,
        progress: Callable[[list[EntryInfo]], Iterable[EntryInfo]] | None = None,
    ) -> tuple[list[EntryInfo], int]:
        """Remove the writes no manifest names once older than ``partial_age_s``, entries written more than
        ``max_age_s`` ago, then the oldest until the total fits ``max_bytes``. An object store keeps no
        time of last use, so age is the time since the entry was written; an entry younger than
        ``partial_age_s`` is never removed, so a run that has just written or found it can read it.
        Returns the removed entries and the bytes freed; ``progress`` wraps the removals (a bar over them)."""
        self._check_writable("collect garbage")
        freed = 0
        for path in self.stale_writes(partial_age_s):
            entry, _, writer = path.rpartition("/")
            objects = self._list("collecting garbage", path)
            freed += sum(int(m["size"]) for m in objects)
            self._remove("collecting garbage", [m["path"] for m in objects] + [f"{entry}/retired-{writer}.json"])
        now = time.time()
        dated = []
        for info in self.entries():
            try:
                written = float(json.loads(self._get("collecting garbage", f"{self._entry(info.key)}/{MANIFEST}"))["written_at"])
            except (FileNotFoundError, ValueError, KeyError, TypeError):  # a storage failure stops gc: never read as age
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
        for info in removed if progress is None else progress(removed):
            self.delete(info.key)  # retired now, its objects collected by a gc after the grace period
            freed += info.nbytes
        return removed, freed
