"""Reading and writing the files users give and get: checked before reading, atomic when written."""

from __future__ import annotations

import io
import os
import secrets
import zipfile
from pathlib import Path

import numpy as np

from dagpipe.errors import InputError

__all__ = ["check_readable_file", "write_atomic", "write_npz"]


def check_readable_file(path: Path, *, field: str | None, what: str) -> None:
    """Raise InputError unless ``path`` is an existing, readable regular file."""
    if not path.exists():
        raise InputError(
            f"the {what} file does not exist; check the path (relative paths are "
            "resolved from the working directory).",
            field=field,
            file=str(path),
        )
    if path.is_dir():
        raise InputError(
            f"the path is a directory, not a {what} file; give the path of the file itself.",
            field=field,
            file=str(path),
        )
    try:
        with path.open("rb") as handle:
            handle.read(1)
    except OSError as exc:
        raise InputError(
            f"the {what} file cannot be read ({exc.strerror}); check its permissions.",
            field=field,
            file=str(path),
        ) from None


def write_atomic(path: Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` through a temporary file and a rename.

    Readers see either the old file or the complete new one, never a
    partial write. The temporary file is opened like any new file (not with
    ``mkstemp``, whose 0600 mode would survive the rename) so the result
    gets the usual umask permissions.
    """
    temporary = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.partial")
    try:
        with temporary.open("xb") as stream:
            stream.write(data)
        os.replace(temporary, path)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise
    return path


def write_npz(path: Path, arrays: dict[str, np.ndarray]) -> Path:
    """Write arrays as a compressed ``.npz`` (what ``numpy.load`` reads), atomically.

    Deflate at level 1, not ``numpy.savez_compressed``'s 6: full-frame
    arrays that are mostly NaN compress about as well in a third of the time.
    """
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as archive:
        for name, array in arrays.items():
            with archive.open(f"{name}.npy", "w", force_zip64=True) as member:
                np.lib.format.write_array(member, np.asanyarray(array), allow_pickle=False)
    return write_atomic(path, buffer.getvalue())
