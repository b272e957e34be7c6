"""Content digests: stable across processes and machines.

No pickle and no Python ``hash()``: values are reduced to canonical JSON and
raw array buffers and fed to xxh3-128. Arrays hash their dtype (with byte
order), shape and bytes without a copy when they are C-contiguous.
"""

from __future__ import annotations

import errno
import json
import re
from functools import singledispatch
from pathlib import Path
from stat import S_ISDIR, S_ISREG
from typing import Any, Mapping

import numpy as np
import xxhash

from dagpipe.fileio import read_json, write_text
from dagpipe.model.data import Data, encode

__all__ = [
    "canonical_json",
    "digest_value",
    "digest_arrays",
    "digest_json",
    "is_digest",
    "FileDigests",
]

_DIGEST = re.compile(r"^[0-9a-f]{32}$")


def is_digest(text: str) -> bool:
    """True for a 128-bit lowercase hex digest (safe to use as a path part)."""
    return bool(_DIGEST.match(text))


def canonical_json(value: Any) -> str:
    """JSON with sorted keys and no whitespace: equal values, equal text."""
    return json.dumps(value, sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=True)


def digest_json(value: Any) -> str:
    return xxhash.xxh3_128_hexdigest(canonical_json(value).encode("utf-8"))


def _update_array(h: "xxhash.xxh3_128", name: str, array: np.ndarray) -> None:
    header = canonical_json([name, array.dtype.str, list(array.shape)])
    h.update(header.encode("utf-8"))
    if array.size:
        buffer = array if array.flags.c_contiguous else np.ascontiguousarray(array)
        h.update(buffer.data.cast("B"))


def digest_arrays(layout: Mapping[str, Any], arrays: Mapping[str, np.ndarray]) -> str:
    """Digest of an encoded value: its layout plus every array it names."""
    h = xxhash.xxh3_128()
    h.update(canonical_json(layout).encode("utf-8"))
    for name in sorted(arrays):
        _update_array(h, name, arrays[name])
    return h.hexdigest()


@singledispatch
def digest_value(value: Any) -> str:
    """Content digest of any value a stage may produce or consume."""
    arrays, layout = encode(value)
    return digest_arrays(layout, arrays)


@digest_value.register
def _(value: np.ndarray) -> str:
    h = xxhash.xxh3_128()
    _update_array(h, "", value)
    return h.hexdigest()


@digest_value.register
def _(value: Data) -> str:
    arrays, layout = encode(value)
    return digest_arrays(layout, arrays)


# What identifies a file's content in the digest memo (a memo of an earlier form lacks some: it is read again).
_MEMO_FIELDS = ("path", "size", "mtime_ns", "ctime_ns", "inode", "device")


class FileDigests:
    """Content digests of files and directories, remembered by path, size and mtime.

    A checkpoint of a few GB is read once; later runs reuse the recorded
    digest while the file is the same file, unchanged: its size,
    modification time, change time, inode and device. The change time is
    what a user cannot set back: an edit that keeps the size and restores
    the modification time (``touch -r``) still moves it, and a file
    replaced by another has another inode. The
    memo lives in ``memo_dir`` (inside the cache root) as one small JSON file
    per path, written by :meth:`flush` once a run has succeeded, so a failed
    run leaves the cache as it was.
    """

    def __init__(self, memo_dir: Path | None) -> None:
        self._memo_dir = memo_dir
        self._seen: dict[tuple[str, int, int, int, int, int], str] = {}
        self._pending: dict[Path, tuple[tuple[str, int, int, int, int, int], str]] = {}

    def digest(self, path: Path) -> str:
        """The file's (or directory's) content digest; a device, FIFO or socket is refused (reading it may not end)."""
        path = Path(path)
        stat = path.stat()
        if S_ISDIR(stat.st_mode):
            h = xxhash.xxh3_128()
            for child in sorted(p for p in path.rglob("*") if not p.is_symlink() and S_ISREG(p.stat().st_mode)):
                h.update(canonical_json([child.relative_to(path).as_posix(), self.digest(child)]).encode())
            return h.hexdigest()
        if not S_ISREG(stat.st_mode):
            raise OSError(errno.EINVAL, "not a regular file (a device, FIFO or socket)", str(path))
        ident = (str(path.resolve()), stat.st_size, stat.st_mtime_ns, stat.st_ctime_ns, stat.st_ino, stat.st_dev)
        if ident in self._seen:
            return self._seen[ident]
        memo = self._memo_path(ident[0])
        if memo is not None:
            try:
                record = read_json(memo)
                if [record.get(k) for k in _MEMO_FIELDS] == list(ident):
                    self._seen[ident] = record["digest"]
                    return str(record["digest"])
            except (OSError, ValueError, KeyError, TypeError):
                pass
        h = xxhash.xxh3_128()
        with open(path, "rb") as handle:
            while chunk := handle.read(1 << 22):
                h.update(chunk)
        digest = h.hexdigest()
        self._seen[ident] = digest
        if memo is not None:
            self._pending[memo] = (ident, digest)
        return digest

    def flush(self) -> None:
        for memo, (ident, digest) in self._pending.items():
            self._remember(memo, ident, digest)
        self._pending.clear()

    def _memo_path(self, resolved: str) -> Path | None:
        if self._memo_dir is None:
            return None
        return self._memo_dir / f"{xxhash.xxh3_128_hexdigest(resolved.encode())}.json"

    @staticmethod
    def _remember(memo: Path, ident: tuple[str, int, int, int, int, int], digest: str) -> None:
        # The memo is an optimisation: a read-only or full cache must not fail the run.
        try:
            memo.parent.mkdir(parents=True, exist_ok=True)
            write_text(memo, canonical_json({**dict(zip(_MEMO_FIELDS, ident)), "digest": digest}))
        except OSError:
            pass
