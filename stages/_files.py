"""Reading and writing the files users give and get: checked before reading, atomic when written."""

from __future__ import annotations

import io
import stat
import zipfile
from pathlib import Path

import numpy as np

from dagpipe.errors import InputError
from dagpipe.fileio import write_atomic

__all__ = ["check_readable_file", "write_atomic", "write_npz"]


SMALL_FILE_BYTES = 16 << 20  # calibration, score and list files are text of a few kB


def check_readable_file(path: Path, *, field: str | None, what: str, max_bytes: int | None = None) -> None:
    """Raise InputError unless ``path`` is an existing, readable regular file (of at most ``max_bytes``).

    A device, FIFO or socket (or a link to one, ``/dev/zero``) is refused
    before anything reads it: reading one may never end.
    """
    try:
        info = path.stat()
    except FileNotFoundError:
        raise InputError(
            f"the {what} file does not exist; check the path (relative paths are resolved from the working directory).",
            field=field,
            file=str(path),
        ) from None
    except OSError as exc:
        raise InputError(f"the {what} file cannot be read ({exc.strerror}).", field=field, file=str(path)) from None
    if stat.S_ISDIR(info.st_mode):
        raise InputError(
            f"the path is a directory, not a {what} file; give the path of the file itself.",
            field=field,
            file=str(path),
        )
    if not stat.S_ISREG(info.st_mode):
        raise InputError(
            f"the path is not a regular file (a device, FIFO or socket); give the {what} file itself.",
            field=field,
            file=str(path),
        )
    if max_bytes is not None and info.st_size > max_bytes:
        raise InputError(
            f"the {what} file is {info.st_size:,} bytes, more than the {max_bytes:,} such a file can be.",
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
