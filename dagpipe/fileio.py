"""Writing files that people read: atomically, and never through a link someone planted.

:func:`write_atomic` writes a temporary file beside the target and renames
it over the target: a reader sees the old file or the whole new one, and a
symbolic link at the target is replaced, never followed. :func:`staged`
writes a whole set of files that way (an out directory): into a staging
directory first, moved into place only once every file is written.
"""

from __future__ import annotations

import os
import secrets
import shutil
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

__all__ = ["staged", "write_atomic", "write_text"]


def write_atomic(path: Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` through a temporary file and a rename; return ``path``.

    The temporary file is opened like any new file (not with ``mkstemp``,
    whose 0600 mode would survive the rename) so the result gets the usual
    umask permissions.
    """
    path = Path(path)
    temporary = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.partial")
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
def staged(directory: Path) -> Iterator[Path]:
    """A staging directory inside ``directory`` whose files are moved into ``directory`` on success.

    Nothing in ``directory`` changes if the block raises (the staging
    directory is removed); each file moves by a rename, which replaces a
    link in ``directory`` rather than writing through it.
    """
    directory.mkdir(parents=True, exist_ok=True)
    stage = directory / f".dagpipe-staging.{os.getpid()}.{secrets.token_hex(4)}.partial"
    stage.mkdir()
    try:
        yield stage
        for item in sorted(stage.iterdir()):
            target = directory / item.name
            if target.is_dir() and not target.is_symlink() and item.is_dir():
                shutil.rmtree(target)
            os.replace(item, target)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
