"""The run records of a cache: one immutable JSON file per run, and that run's log beside it.

A record is written once, under a name no other run can take, and never
rewritten: ``runs/<id>.json`` (and ``runs/<id>.log``) beside the cache's
entries, created by a hard link from a finished temporary file, which fails
rather than replace a file of that name. Concurrent runs each add their own
files, so nothing needs a lock, and a reader sees a record whole or not at
all. With an object store behind the cache, each record is also created
there (create-only), so that every machine sharing the store sees every
run. An id is the run's start time in UTC, to the millisecond, and six
random hex digits (``20261225-051200.042-3fa9c1``): ids sort by time, and a
unique prefix names a run, as ``latest`` names the newest.
"""

from __future__ import annotations

import json
import logging
import os
import re
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterator, Mapping

from dagpipe.errors import CacheError, InputError
from dagpipe.fileio import os_error, read_json

if TYPE_CHECKING:
    from dagpipe.cache.objects import ObjectStore

__all__ = ["LATEST", "RUN_ID", "RunRecords", "new_run_id"]

RUN_ID = re.compile(r"^\d{8}-\d{6}\.\d{3}-[0-9a-f]{6}$")
logger = logging.getLogger("dagpipe")

_PREFIX = "runs/"
LATEST = "latest"


def new_run_id(started: float) -> str:
    """An id for a run that started at ``started`` (seconds since the epoch): its time in UTC to the
    millisecond, so that ids sort as the runs started, and six random hex digits."""
    whole = int(started)
    milliseconds = min(int((started - whole) * 1000), 999)
    return f"{time.strftime('%Y%m%d-%H%M%S', time.gmtime(whole))}.{milliseconds:03d}-{os.urandom(3).hex()}"


class RunRecords:
    """The records under ``root`` (None: in this process's memory), and in ``remote`` when given."""

    def __init__(self, root: str | Path | None, remote: "ObjectStore | None" = None) -> None:
        self.root = None if root is None else Path(root)
        self.remote = remote
        self._memory: dict[str, tuple[dict[str, Any], str]] = {}

    def add(self, record: Mapping[str, Any], log: str = "") -> str:
        """Keep ``record`` (which holds its ``id``) and its log; returns the id. Refuses an id already kept."""
        run_id = str(record["id"])
        if not RUN_ID.match(run_id):
            raise ValueError(f"not a run id: {run_id!r}")
        data = json.dumps(record, indent=1, allow_nan=True)
        if self.root is None:
            if run_id in self._memory:
                raise CacheError(f"a run with id {run_id} is kept already")
            self._memory[run_id] = (json.loads(data), log)
            return run_id
        folder = self.root
        try:
            folder.mkdir(parents=True, exist_ok=True)
            for suffix, text in ((".log", log), (".json", data)):  # the record last: a record names a whole log
                _create(folder / f"{run_id}{suffix}", text.encode("utf-8"))
        except OSError as exc:
            raise os_error(exc, folder, "keep the run's record") from None
        if self.remote is not None:
            try:
                self.remote.put_object("keep the run's record", f"{_PREFIX}{run_id}.log", log.encode("utf-8"))
                self.remote.put_object("keep the run's record", f"{_PREFIX}{run_id}.json", data.encode("utf-8"))
            except CacheError as exc:  # kept here all the same: only the other machines do not see it
                logger.warning("run %s: its record is kept in %s but not in the object store: %s", run_id, folder, exc)
        return run_id

    def ids(self) -> list[str]:
        """Every kept run's id, oldest first."""
        found: set[str] = set(self._memory)
        if self.root is not None and self.root.is_dir():
            found |= {p.stem for p in self.root.glob("*.json") if RUN_ID.match(p.stem)}
        if self.remote is not None:
            found |= {
                name.removeprefix(_PREFIX).removesuffix(".json")
                for name in self.remote.object_names("list the runs' records", _PREFIX)
                if name.endswith(".json") and RUN_ID.match(name.removeprefix(_PREFIX).removesuffix(".json"))
            }
        return sorted(found)

    def resolve(self, reference: str) -> str:
        """The id that ``reference`` names: an id, a prefix of exactly one, or ``latest`` (the newest run)."""
        ids = self.ids()
        if reference in ids:
            return reference
        if reference == LATEST and ids:
            return ids[-1]
        matches = [i for i in ids if i.startswith(reference)] if reference else []
        if len(matches) == 1:
            return matches[0]
        where = str(self.root) if self.root is not None else "this process's memory"
        if not matches:
            raise InputError(f"no run {reference!r} in the records of this cache ({where}); `dagpipe runs ls` lists them", field="run")
        raise InputError(f"{reference!r} names {len(matches)} runs ({', '.join(matches[:5])}...): give more of the id", field="run")

    def get(self, reference: str) -> dict[str, Any]:
        """The record ``reference`` names (:meth:`resolve`)."""
        return self._read(self.resolve(reference))

    def _read(self, run_id: str) -> dict[str, Any]:
        """The record of the run ``run_id`` (a whole id: no listing to resolve it)."""
        if run_id in self._memory:
            copy: dict[str, Any] = json.loads(json.dumps(self._memory[run_id][0]))
            return copy
        path = None if self.root is None else self.root / f"{run_id}.json"
        try:
            if path is not None and path.is_file():
                record: dict[str, Any] = read_json(path)
            else:
                assert self.remote is not None
                record = json.loads(self.remote.get_object("read the run's record", f"{_PREFIX}{run_id}.json"))
        except (OSError, ValueError) as exc:
            raise CacheError(f"the record of run {run_id} cannot be read ({exc})", path=str(path)) from None
        return record

    def log(self, reference: str) -> str:
        """The log the run ``reference`` names wrote."""
        run_id = self.resolve(reference)
        if run_id in self._memory:
            return self._memory[run_id][1]
        path = None if self.root is None else self.root / f"{run_id}.log"
        if path is not None and path.is_file():
            return path.read_text(errors="replace")
        if self.remote is not None:
            return self.remote.get_object("read the run's log", f"{_PREFIX}{run_id}.log").decode("utf-8", "replace")
        return ""

    def records(self) -> Iterator[dict[str, Any]]:
        """Every record, oldest first (one that cannot be read is skipped)."""
        for run_id in self.ids():
            try:
                yield self._read(run_id)
            except CacheError:
                continue

    def previous(self, record: Mapping[str, Any]) -> dict[str, Any] | None:
        """The last run of the same graph (and kind) before ``record``, or None."""
        earlier = [i for i in self.ids() if i < record["id"]]
        for run_id in reversed(earlier):
            other = self._read(run_id)
            if other.get("graph") == record.get("graph") and other.get("kind") == record.get("kind"):
                return other
        return None


def _create(path: Path, data: bytes) -> None:
    """Write ``path`` whole, failing (FileExistsError) where a file of that name is: a hard link of a finished
    temporary file, which never replaces one."""
    temporary = path.with_name(f".{path.name}.{os.getpid()}.{os.urandom(4).hex()}.partial")
    try:
        with open(temporary, "xb") as out:
            out.write(data)
            out.flush()
            os.fsync(out.fileno())
        os.link(temporary, path)
    finally:
        temporary.unlink(missing_ok=True)
