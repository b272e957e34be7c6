"""Files dagpipe writes and reads back: atomically, bounded, and never through a link someone planted.

:func:`write_atomic` writes a temporary file beside the target and renames
it over the target: a reader sees the old file or the whole new one, and a
symbolic link at the target is replaced, never followed. :func:`staged`
writes a whole set of files that way (an out directory): into a staging
directory first, moved into place only once every file is written.
:func:`read_json` reads back what dagpipe wrote (records, memos, summaries)
as a regular file of bounded size, refusing a link, device or FIFO in its
place before reading anything.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import stat
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator

from dagpipe.errors import CacheError

__all__ = ["open_regular", "os_error", "read_json", "safe_component", "staged", "write_atomic", "write_text"]

MAX_JSON_BYTES = 64 << 20  # records and summaries are kilobytes; metrics of thousands of branches a few MB


def read_json(path: Path, *, max_bytes: int = MAX_JSON_BYTES) -> Any:
    """The JSON value in ``path``, a regular file of at most ``max_bytes``.

    Raises FileNotFoundError when there is none, ValueError when something
    else is in its place (a link, a device, a FIFO: opened without following
    and without blocking), when it is larger, or when it is not JSON (nesting
    too deep for the parser included).
    """
    fd = open_regular(path, os.O_RDONLY)
    with os.fdopen(fd, "rb") as stream:
        info = os.fstat(stream.fileno())
        if info.st_size > max_bytes:
            raise ValueError(f"{path} has {info.st_size:,} bytes, more than the {max_bytes:,} expected")
        data = stream.read(max_bytes + 1)
    try:
        return json.loads(data)
    except RecursionError:
        raise ValueError(f"{path} nests too deeply to be a file dagpipe wrote") from None


def open_regular(path: Path, flags: int, mode: int = 0o644) -> int:
    """A descriptor of the regular file at ``path`` (``os.open`` with ``flags``), never through a link and never
    waiting on a FIFO; ValueError when a link or something other than a regular file is in its place (OSError
    as ``os.open`` raises it otherwise)."""
    try:
        fd = os.open(path, flags | os.O_NOFOLLOW | os.O_NONBLOCK, mode)
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise ValueError(f"{path} is a symbolic link, not a file dagpipe wrote") from None
        raise
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise ValueError(f"{path} is not a regular file (a device, FIFO or socket)")
    return fd


def write_atomic(path: Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` through a temporary file and a rename; return ``path``.

    The temporary file is opened like any new file (not with ``mkstemp``,
    whose 0600 mode would survive the rename) so the result gets the usual
    umask permissions.
    """
    path = Path(path)
    temporary = path.with_name(f".{path.name}.{os.getpid()}.{os.urandom(4).hex()}.partial")
    try:
        with temporary.open("xb") as stream:
            stream.write(data)
        os.replace(temporary, path)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise
    return path


def write_text(path: Path, text: str) -> Path:
    return write_atomic(path, text.encode("utf-8"))


@contextmanager
def staged(directory: Path, *, last: tuple[str, ...] = ()) -> Iterator[Path]:
    """A staging directory inside ``directory`` whose files are moved into ``directory`` on success.

    Nothing in ``directory`` changes if the block raises (the staging
    directory is removed), nor when a directory stands where a file is to
    go: every target is checked before the first move. Each file moves by
    a rename, which replaces a link in ``directory`` rather than writing
    through it; the names in ``last`` (an index of the others) move last.
    """
    directory.mkdir(parents=True, exist_ok=True)
    stage = directory / f".dagpipe-staging.{os.getpid()}.{os.urandom(4).hex()}.partial"
    stage.mkdir()
    try:
        yield stage
        items = sorted(stage.iterdir(), key=lambda p: (p.name in last, p.name))
        for item in items:
            target = directory / item.name
            if target.is_dir() and not target.is_symlink() and not item.is_dir():
                raise IsADirectoryError(errno.EISDIR, "a directory stands where an output file goes", str(target))
        for item in items:
            target = directory / item.name
            if target.is_dir() and not target.is_symlink() and item.is_dir():
                shutil.rmtree(target)
            os.replace(item, target)
    finally:
        shutil.rmtree(stage, ignore_errors=True)


_MAX_COMPONENT = 100


def safe_component(name: str) -> str:
    """``name`` as one path component: characters other than letters, digits and ``-_.=,+`` become ``_``;
    a name longer than 100 characters keeps its first 80 and a digest of the whole (file systems take 255 bytes)."""
    safe = "".join(c if c.isascii() and (c.isalnum() or c in "-_.=,+") else "_" for c in name).lstrip(".") or "_"
    if len(safe) > _MAX_COMPONENT:
        import xxhash  # lazy, for start-up: xxhash

        safe = f"{safe[:80]}-{xxhash.xxh3_64_hexdigest(name.encode())}"
    return safe


def os_error(exc: OSError, path: Path, doing: str) -> CacheError:
    if exc.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG):
        return CacheError(
            f"no space left (disk full, quota or file size limit) while {doing}; free space or point --cache elsewhere", path=str(path)
        )
    if exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        return CacheError(f"the cache is not writable while {doing}; fix its permissions or point --cache elsewhere", path=str(path))
    return CacheError(f"{exc.strerror or exc} while {doing}", path=str(path))
