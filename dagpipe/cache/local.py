"""The content-addressed cache: one zarr v3 group per stage computation.

Layout under the cache root::

    entries/<k[:2]>/<key>/    a zarr group: one uint8 array per output, in
                              which the output's arrays lie packed (bool
                              arrays bit-packed), compressed with LZ4;
                              attributes["dagpipe"] = outputs (layout, digest,
                              where each array lies), provenance and a
                              manifest of file sizes
    tmp/                      entries being written (``*.partial``)

(:class:`dagpipe.cache.Cache` keeps the run history and the digest memos
beside them, in ``nodes/``, ``files/`` and ``code/``.)

An entry is written under ``tmp/`` and renamed into place, so a process
killed at any moment leaves either no entry or a complete one; a leftover
``.partial`` directory is never read and is removed by ``gc``. Two writers of
the same key both succeed: the second rename finds the entry present and
throws its copy away. Reading checks the manifest (cheap) on lookup and the
content digest of every output on load; a mismatch raises
:class:`CorruptEntry`, and the runner discards the entry and recomputes.
"""

from __future__ import annotations

import dataclasses
import errno
import os
import shutil
import time
import uuid
from pathlib import Path
from stat import S_ISREG
from typing import Any, Callable, Iterable, Iterator, Mapping

import numpy as np

from dagpipe.cache.store import EntryInfo, Store, check_key
from dagpipe.errors import CacheError, CorruptEntry, InputError
from dagpipe.fileio import os_error, read_json
from dagpipe.model.data import decode, encode
from dagpipe.model.hashing import digest_arrays, is_digest

__all__ = ["FORMAT", "LocalZarrStore", "PackedZarrStore", "is_transient"]


FORMAT = 2  # 1: one zarr array per stored array


_MAX_METADATA_BYTES = 256 << 20


_CHUNK_BYTES = 64 << 20


_ALIGN = 16  # packed arrays start on 16-byte boundaries, so their views are aligned


def _pack(arrays: Mapping[str, np.ndarray]) -> tuple[np.ndarray, list[list[Any]]]:
    """One output's arrays as one uint8 buffer, and where each lies in it.

    Each row of the table is ``[name, dtype, shape, offset, nbytes, bits]``;
    bool arrays are stored as bits (``numpy.packbits``), every other array
    as its C-order bytes, each from an offset aligned to 16 bytes. Few
    large writes, not one small array per crop, are what keeps the cache
    cheaper than the stages it saves.
    """
    parts, table, offset = [], [], 0
    for name in sorted(arrays):
        array = np.ascontiguousarray(arrays[name])
        bits = array.dtype == bool
        data = np.packbits(array.reshape(-1)) if bits else array.reshape(-1).view(np.uint8)
        padding = -offset % _ALIGN
        if padding:
            parts.append(np.zeros(padding, np.uint8))
            offset += padding
        table.append([name, array.dtype.str, list(array.shape), offset, int(data.size), bits])
        parts.append(data)
        offset += data.size
    packed = np.concatenate(parts) if parts else np.zeros(0, np.uint8)
    return packed, table


def _unpack(packed: np.ndarray, table: list[list[Any]]) -> dict[str, np.ndarray]:
    """The arrays :func:`_pack` packed (numeric ones as views of ``packed``)."""
    arrays = {}
    for name, dtype, shape, offset, nbytes, bits in table:
        data = packed[offset : offset + nbytes]
        count = int(np.prod(shape, dtype=np.int64))
        if bits:
            arrays[name] = np.unpackbits(data, count=count).view(bool).reshape(shape)
        else:
            arrays[name] = data.view(np.dtype(dtype)).reshape(shape)
    return arrays


def is_transient(exc: BaseException) -> bool:
    """Whether a failure to read is the storage's (a network, a disk, a service that did not answer), not
    damage of what was stored: a missing object is damage, a connection reset is not."""
    if isinstance(exc, FileNotFoundError):
        return False
    if isinstance(exc, (OSError, TimeoutError)):
        return True
    return type(exc).__module__.split(".")[0] == "obstore"  # the object store's client: any error but a missing object


def _entry_size(path: Path) -> int:
    if path.is_symlink() or path.parent.is_symlink():
        return 0
    return sum(p.lstat().st_size for p in path.rglob("*") if not p.is_symlink() and p.is_file())


def _remove(path: Path) -> None:
    """Remove a file, a directory tree or a link (the link itself, never what it points to)."""
    if path.is_symlink() or not path.is_dir():
        path.unlink(missing_ok=True)
    else:
        shutil.rmtree(path, ignore_errors=True)


class PackedZarrStore(Store):
    """What the zarr-backed stores share: each output one packed uint8 array of a zarr group (bools as
    bits, LZ4), read back verified against its content digest. A subclass says where an output's
    array lies (:meth:`_array_store`) and reads an entry's metadata without side effects
    (:meth:`_read_info`)."""

    def _array_store(self, info: EntryInfo, output: str) -> Any:
        raise NotImplementedError

    def _read_info(self, key: str) -> EntryInfo | None:
        raise NotImplementedError

    def load(self, info: EntryInfo, output: str) -> Any:
        return decode(info.outputs[output]["layout"], self._verified_arrays(info, output))

    def _verified_arrays(self, info: EntryInfo, output: str) -> dict[str, np.ndarray]:
        record = info.outputs[output]
        layout = record["layout"]
        arrays: dict[str, np.ndarray] = {}
        if record["arrays"]:  # values without arrays live wholly in the metadata
            import zarr  # lazy, for start-up: zarr

            try:
                packed = np.asarray(zarr.open_array(self._array_store(info, output), mode="r", zarr_format=3)[...])
                arrays = _unpack(packed, record["arrays"])
            except Exception as exc:  # noqa: BLE001 - zarr and codecs raise many kinds on damaged or missing chunks
                if is_transient(exc):  # the storage failed to answer: the entry may well be whole
                    raise CacheError(f"reading entry {info.key} failed: {type(exc).__name__}: {exc}; run again") from None
                raise CorruptEntry(info.key, f"output '{output}' cannot be read ({type(exc).__name__}: {exc})") from None
        digest = digest_arrays(layout, arrays)
        if digest != record["digest"]:
            raise CorruptEntry(info.key, f"output '{output}' has digest {digest}, {record['digest']} was recorded")
        return arrays

    @staticmethod
    def _write_outputs(group: Any, outputs: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
        """Each output as one packed array of ``group``; the records the entry's metadata keeps."""
        from zarr.codecs import BloscCodec  # lazy, for start-up: zarr

        records = {}
        for port, value in outputs.items():
            arrays, layout = encode(value, prefix=port)
            packed, table = _pack(arrays)
            if table:
                stored = group.create_array(
                    port,
                    shape=packed.shape,
                    dtype=np.uint8,
                    chunks=(min(max(1, packed.size), _CHUNK_BYTES),),
                    compressors=BloscCodec(cname="lz4", clevel=1, shuffle="noshuffle"),
                    fill_value=0,
                    # zarr would otherwise scan every chunk for fill values: 6x the write itself
                    config={"write_empty_chunks": True},
                )
                if packed.size:
                    stored[...] = packed
            records[port] = {"digest": digest_arrays(layout, arrays), "layout": layout, "arrays": table, "type": layout.get("type")}
        return records

    def verify(self, key: str) -> str | None:
        """Fully check one entry (metadata, files, every output's digest); the problem or None."""
        try:
            info = self._read_info(key)
            if info is None:
                return "missing"
            for output in info.outputs:
                self._verified_arrays(info, output)
        except CorruptEntry as exc:
            return exc.reason
        return None


class LocalZarrStore(PackedZarrStore):
    """A cache in a local directory (every worker of a cluster may share it)."""

    def __init__(self, root: str | os.PathLike[str], *, read_only: bool = False) -> None:
        self.root = Path(root).absolute()
        self.read_only = read_only
        if self.root.exists() and not self.root.is_dir():
            raise InputError(
                "the cache root is not a directory: give a directory (it is created if missing)", field="cache", file=str(root)
            )

    def _entry_path(self, key: str) -> Path:
        check_key(key)
        return self.root / "entries" / key[:2] / key

    def lookup(self, key: str) -> EntryInfo | None:
        info = self._read_info(key)
        if info is not None:
            try:
                os.utime(self._entry_path(key))  # last use, for gc by age
            except OSError:
                pass
        return info

    def _read_info(self, key: str) -> EntryInfo | None:
        path = self._entry_path(key)
        if path.is_symlink():
            raise CorruptEntry(key, "the entry is a symbolic link, not a directory the cache wrote")
        if path.parent.is_symlink():
            raise CorruptEntry(key, f"its shard directory {path.parent.name} is a symbolic link, not a directory the cache wrote")
        try:
            document = read_json(path / "zarr.json", max_bytes=_MAX_METADATA_BYTES)
        except FileNotFoundError:
            if path.is_dir():
                raise CorruptEntry(key, "its zarr.json metadata is missing") from None
            return None
        except ValueError as exc:
            raise CorruptEntry(key, f"its zarr.json is not metadata the cache wrote ({exc})") from None
        except OSError as exc:
            raise CorruptEntry(key, f"metadata unreadable: {exc}") from None
        try:
            meta = document["attributes"]["dagpipe"]
            if meta["format"] != FORMAT:
                raise CorruptEntry(key, f"it is in store format {meta['format']} of an older dagpipe; 'dagpipe cache gc' removes it")
            outputs, provenance, manifest = meta["outputs"], meta["provenance"], meta["files"]
            if meta["key"] != key:
                raise ValueError("key mismatch")
        except (ValueError, KeyError, TypeError) as exc:
            raise CorruptEntry(key, f"broken metadata ({exc})") from None
        try:
            total = (path / "zarr.json").lstat().st_size
        except OSError as exc:
            raise CorruptEntry(key, f"metadata unreadable: {exc}") from None
        # a directory of the entry swapped for a link would be read through like the files in it
        for folder in sorted({parent for rel in manifest for parent in Path(rel).parents if parent != Path(".")}):
            if (path / folder).is_symlink():
                raise CorruptEntry(key, f"directory {folder} is a symbolic link, not a directory the cache wrote", provenance)
        for rel, size in manifest.items():
            file = path / rel
            try:
                info = file.lstat()
            except OSError:
                raise CorruptEntry(key, f"file {rel} is missing", provenance) from None
            actual = info.st_size
            # a link or device in its place would be read through: never the file the cache wrote
            if not S_ISREG(info.st_mode):
                raise CorruptEntry(key, f"file {rel} is not a regular file (a link, device or FIFO)", provenance)
            if actual != size:
                raise CorruptEntry(key, f"file {rel} has {actual} bytes, {size} were written", provenance)
            total += actual
        return EntryInfo(key, outputs, provenance, path, total)

    def _array_store(self, info: EntryInfo, output: str) -> Any:
        return str(self._entry_path(info.key) / output)

    def save(self, key: str, outputs: Mapping[str, Any], provenance: Mapping[str, Any]) -> EntryInfo:
        import zarr  # lazy, for start-up: zarr

        self._check_writable(f"store entry {key}")
        final = self._entry_path(key)
        tmp_root = self.root / "tmp"
        tmp = tmp_root / f"{key}.{os.getpid()}.{uuid.uuid4().hex[:8]}.partial"
        try:
            tmp_root.mkdir(parents=True, exist_ok=True)
            group = zarr.open_group(str(tmp), mode="w")
            records = self._write_outputs(group, outputs)
            manifest = {
                p.relative_to(tmp).as_posix(): p.stat().st_size
                for p in tmp.rglob("*")
                if p.is_file() and p.relative_to(tmp).as_posix() != "zarr.json"
            }
            group.attrs["dagpipe"] = {
                "format": FORMAT,
                "key": key,
                "outputs": records,
                "provenance": dict(provenance),
                "files": manifest,
            }
            final.parent.mkdir(parents=True, exist_ok=True)
            created = self._place(key, tmp, final)
        except OSError as exc:
            shutil.rmtree(tmp, ignore_errors=True)
            raise os_error(exc, self.root, f"storing entry {key}") from None
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        info = self._read_info(key)
        if info is None:
            raise CacheError(f"entry {key} vanished right after it was stored", path=str(final))
        return dataclasses.replace(info, created=created)

    def _place(self, key: str, tmp: Path, final: Path, attempts: int = 3) -> bool:
        """Rename the written ``tmp`` to ``final``; True when this process's entry is the one in place. An entry
        already there that reads whole is kept (another process stored it first); one that does not (damaged,
        or being discarded by another process) gives way to ours, or the store would report its damage as ours."""
        for _ in range(attempts):
            try:
                os.rename(tmp, final)
                return True
            except OSError as exc:
                if exc.errno not in (errno.EEXIST, errno.ENOTEMPTY):
                    raise
            try:
                whole = self._read_info(key) is not None
            except CorruptEntry:
                whole = False
            if whole:
                shutil.rmtree(tmp, ignore_errors=True)
                return False
            self.delete(key)
        raise OSError(errno.EEXIST, f"another process keeps replacing entry {key}", str(final))

    def delete(self, key: str) -> None:
        self._check_writable(f"delete entry {key}")
        path = self._entry_path(key)
        if path.parent.is_symlink():  # the link goes, never what it points to
            _remove(path.parent)
            return
        if not os.path.lexists(path):
            return
        trash = self.root / "tmp" / f"{key}.{os.getpid()}.{uuid.uuid4().hex[:8]}.discarded.partial"
        try:
            trash.parent.mkdir(parents=True, exist_ok=True)
            os.rename(path, trash)
        except FileNotFoundError:
            return
        except OSError as exc:
            raise os_error(exc, path, f"discarding entry {key}") from None
        _remove(trash)

    def entries(self) -> Iterator[EntryInfo]:
        base = self.root / "entries"
        if not base.is_dir():
            return
        for shard in sorted(base.iterdir()):
            if not shard.is_dir():
                continue
            # a shard that is a link is listed (its entries reported corrupt), never read through
            for path in sorted(shard.iterdir()):
                if not is_digest(path.name):
                    continue
                try:
                    info = self._read_info(path.name)  # a link in the entries is reported corrupt, never followed
                except CorruptEntry as exc:
                    info = EntryInfo(path.name, {}, {**exc.provenance, "corrupt": exc.reason}, path, _entry_size(path))
                if info is not None:
                    yield info

    # --- maintenance ---------------------------------------------------------------

    def stale_partials(self, older_than_s: float = 0.0) -> list[Path]:
        """Leftovers in ``tmp/``: writes older than ``older_than_s`` (a writer may still be busy with a newer
        one), and every discarded entry (nothing uses one once it is renamed away)."""
        tmp = self.root / "tmp"
        if not tmp.is_dir():
            return []
        now = time.time()
        found = []
        for path in tmp.iterdir():
            if not path.name.endswith(".partial"):
                continue
            try:
                if path.name.endswith(".discarded.partial") or now - path.lstat().st_mtime >= older_than_s:
                    found.append(path)
            except FileNotFoundError:
                continue
        return found

    def gc(
        self,
        *,
        max_age_s: float | None = None,
        max_bytes: int | None = None,
        partial_age_s: float = 3600.0,
        progress: Callable[[list[EntryInfo]], Iterable[EntryInfo]] | None = None,
    ) -> tuple[list[EntryInfo], int]:
        """Remove entries unused for ``max_age_s`` and then the least recently used
        until the total fits ``max_bytes``; remove ``.partial`` leftovers older
        than ``partial_age_s``. Never follows symbolic links. Returns the removed
        entries and the bytes freed. ``progress`` wraps the removals (a bar over them: it yields each entry of
        the list it is given).
        """
        removed: list[EntryInfo] = []
        freed = 0
        for path in self.stale_partials(partial_age_s):
            freed += _entry_size(path) if path.is_dir() and not path.is_symlink() else path.lstat().st_size
            _remove(path)
        entries = list(self.entries())
        used = {e.key: self._entry_path(e.key).lstat().st_mtime for e in entries}
        entries.sort(key=lambda e: used[e.key])
        now = time.time()
        keep = []
        for info in entries:
            if max_age_s is not None and now - used[info.key] > max_age_s:
                removed.append(info)
            else:
                keep.append(info)
        if max_bytes is not None:
            total = sum(e.nbytes for e in keep)
            while keep and total > max_bytes:
                oldest = keep.pop(0)
                removed.append(oldest)
                total -= oldest.nbytes
        for info in removed if progress is None else progress(removed):
            self.delete(info.key)
            freed += info.nbytes
        return removed, freed
