"""A cache as the runner uses it: the entry store, the run history and the digest memos.

:func:`open_cache` opens the local one (a directory); :meth:`Cache.memory`
makes one that lives in this process, for tests and notebooks. The parts
are separate objects with separate jobs: a :class:`~dagpipe.cache.store.Store`
holds entries by key, a :class:`~dagpipe.cache.history.RunHistory` the records
of past runs, and the memos remember file digests and code fingerprints
so that they are not recomputed.
"""

from __future__ import annotations

import functools
import os
import stat
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import unquote, urlsplit

import xxhash

from dagpipe.cache.history import RunHistory
from dagpipe.cache.layered import LayeredStore
from dagpipe.cache.local import LocalZarrStore
from dagpipe.cache.memory import MemoryStore
from dagpipe.cache.objects import ObjectStore
from dagpipe.cache.runs import RunRecords
from dagpipe.cache.store import Store
from dagpipe.errors import InputError
from dagpipe.model.codehash import CodeMemo
from dagpipe.model.hashing import FileDigests

__all__ = ["Cache", "cache_location", "is_url", "open_cache", "open_store"]


@dataclass
class Cache:
    store: Store
    history: RunHistory
    files: FileDigests
    code: CodeMemo
    root: Path | None = None  # the local directory: the cache's own, or a remote cache's records
    url: str | None = None  # a cache on object storage (behind the local directory, when both are given)

    @classmethod
    def local(cls, root: str | os.PathLike[str], *, read_only: bool = False) -> "Cache":
        """The cache in directory ``root``: ``entries/`` and ``tmp/`` (the store), ``nodes/`` (the
        history), ``files/`` and ``code/`` (the memos)."""
        store = LocalZarrStore(root, read_only=read_only)
        return cls(store, RunHistory(store.root / "nodes"), FileDigests(store.root / "files"), CodeMemo(store.root / "code"), store.root)

    @classmethod
    def remote(cls, url: str, *, read_only: bool = False) -> "Cache":
        """The cache at an object-store URL (``s3://bucket/prefix``, ``memory://name``): its entries
        there, its run history and memos in a local directory of this machine
        (``$DAGPIPE_STATE`` or ``~/.cache/dagpipe``, one per URL)."""
        store = ObjectStore(url, read_only=read_only)
        base = Path(os.environ.get("DAGPIPE_STATE") or Path.home() / ".cache" / "dagpipe")
        local = base / f"remote-{xxhash.xxh3_64_hexdigest(store.url.encode())}"
        return cls(store, RunHistory(local / "nodes"), FileDigests(local / "files"), CodeMemo(local / "code"), local, store.url)

    @classmethod
    def layered(cls, root: str | os.PathLike[str], remote: str, *, read_only: bool = False) -> "Cache":
        """The local cache in ``root`` in front of the one at URL ``remote``: reads fall through to the
        remote and are kept locally, writes go to both."""
        local = cls.local(root, read_only=read_only)
        upstream = ObjectStore(remote, read_only=read_only)
        return cls(
            LayeredStore(local.store, upstream, read_only=read_only), local.history, local.files, local.code, local.root, upstream.url
        )

    @classmethod
    def memory(cls) -> "Cache":
        """A cache that lives in this process only (nothing is written to disk)."""
        return cls(MemoryStore(), RunHistory(None), FileDigests(None), CodeMemo(None))

    @functools.cached_property
    def runs(self) -> RunRecords:
        """The records of the runs made through this cache (:mod:`dagpipe.cache.runs`): in ``runs/`` of its local
        directory, and in its object store too when there is one."""
        store: Any = self.store
        while hasattr(store, "target"):  # a store writing behind a live run: the store it writes to
            store = store.target
        remote = store.remote if isinstance(store, LayeredStore) else store
        return RunRecords(None if self.root is None else self.root / "runs", remote if isinstance(remote, ObjectStore) else None)

    @property
    def shared(self) -> bool:
        """Whether worker processes can use it (they reopen it by its directory or URL; a ``memory://`` store
        is one process's own, whatever its URL says)."""
        if self.url is not None and self.url.lower().startswith("memory://"):
            return False
        return self.root is not None

    def flush_memos(self) -> None:
        """Persist remembered file digests and code fingerprints (after a successful run)."""
        self.files.flush()
        self.code.flush()

    def __reduce__(self) -> tuple[Any, ...]:
        # a worker reopens the directory: its memos are its own, not copies of this process's

        if isinstance(self.store, LayeredStore):
            return (_reopen_layered, (str(self.root), self.url, self.store.read_only))
        if self.url is not None:
            return (_reopen_url, (self.url, self.store.read_only))
        if self.root is None:
            raise TypeError("an in-memory cache cannot travel to another process; give a cache directory")
        return (_reopen, (str(self.root), self.store.read_only))


def _reopen(root: str, read_only: bool) -> Cache:
    return Cache.local(root, read_only=read_only)


def _reopen_url(url: str, read_only: bool) -> Cache:
    return Cache.remote(url, read_only=read_only)


def _reopen_layered(root: str, url: str, read_only: bool) -> Cache:
    return Cache.layered(root, url, read_only=read_only)


def open_cache(cache: "str | os.PathLike[str] | Cache | None" = None, *, remote: str | None = None) -> Cache:
    """``cache`` itself, or the cache at that directory or URL (``s3://...``, ``memory://...``,
    ``file://...``), ``$DAGPIPE_CACHE`` or ``./cache``; with ``remote`` (or ``$DAGPIPE_REMOTE``), that
    local directory in front of the cache at the remote URL."""
    if isinstance(cache, Cache):
        return cache
    remote = remote or os.environ.get("DAGPIPE_REMOTE") or None
    url, text = cache_location(cache)
    if url is not None:
        if remote:
            raise InputError("--remote puts a local cache in front of a remote one: give --cache a directory", field="cache", file=url)
        return Cache.remote(url)
    assert text is not None
    return Cache.layered(text, remote) if remote else Cache.local(text)


def open_store(root: str | os.PathLike[str] | None) -> LocalZarrStore | ObjectStore:
    """The store at ``root`` (a directory or an object-store URL), ``$DAGPIPE_CACHE`` or ``./cache``
    (for maintenance: ``ls``, ``du``, ``gc``, ``verify``)."""
    url, directory = cache_location(root)
    return ObjectStore(url) if url is not None else LocalZarrStore(str(directory))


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
    parts = urlsplit(url)
    if parts.username or parts.password:
        shown = f"file://***@{parts.hostname or ''}{parts.path}"
        raise InputError(
            "a cache URL must not hold credentials, and a file:// URL names a local directory: file:///path/to/cache",
            field="cache",
            file=shown,
        )
    if parts.netloc not in ("", "localhost") or not parts.path.startswith("/") or parts.query or parts.fragment:
        raise InputError("a file:// cache URL names an absolute directory: file:///path/to/cache", field="cache", file=url)
    return unquote(parts.path)
