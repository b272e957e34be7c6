"""The store that writes behind the run: saves return at once, reads never miss, a failed write is loud, a kill
loses only what was still waiting."""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

import dagpipe
from dagpipe.cache.behind import WriteBehindStore
from dagpipe.cache.local import LocalZarrStore
from dagpipe.cache.store import Store
from dagpipe.cache.testing import ConformanceValue, StoreConformance, key
from dagpipe.errors import CacheError
from tests.conftest import write

ROOT = Path(__file__).resolve().parents[3]


class TestWriteBehindStore(StoreConformance):
    shared = False  # its writer is a thread of this process

    def make_store(self, tmp_path: Path, *, read_only: bool = False) -> Store:
        return WriteBehindStore(LocalZarrStore(tmp_path / "cache", read_only=read_only))


class Gated(LocalZarrStore):
    """A directory store whose saves wait for ``gate`` (a slow disk), or fail with ``fails``."""

    def __init__(self, root: Path) -> None:
        super().__init__(root)
        self.gate = threading.Event()
        self.fails: Exception | None = None

    def save(self, key, outputs, provenance):
        self.gate.wait(30)
        if self.fails is not None:
            raise self.fails
        return super().save(key, outputs, provenance)


def _value(n: int) -> dict[str, ConformanceValue]:
    return {"v": ConformanceValue(np.arange(n, dtype=np.float32))}


def test_a_save_returns_before_the_disk_and_the_entry_is_read_from_memory_until_then(tmp_path):
    disk = Gated(tmp_path / "cache")
    store = WriteBehindStore(disk)
    info = store.save(key("a"), _value(5), {"stage": "toy"})
    assert info.created and disk.lookup(key("a")) is None  # not written yet
    assert store.lookup(key("a")).digest("v") == info.digest("v")
    np.testing.assert_array_equal(store.load(info, "v").values, np.arange(5))
    disk.gate.set()
    store.flush()
    stored = disk.lookup(key("a"))
    assert stored is not None and stored.digest("v") == info.digest("v") and stored.provenance["stage"] == "toy"
    # the info handed out while it waited still reads it, now from the disk
    np.testing.assert_array_equal(store.load(info, "v").values, np.arange(5))
    assert [e.key for e in store.entries()] == [key("a")]
    store.close()


def test_a_failed_write_is_said_once_and_tried_again_until_the_disk_takes_it(tmp_path):
    disk = Gated(tmp_path / "cache")
    disk.fails = OSError(28, "No space left on device")
    disk.gate.set()
    store = WriteBehindStore(disk)
    info = store.save(key("a"), _value(3), {})
    with pytest.raises(CacheError, match="writing entry .* behind the run failed: OSError.*No space left"):
        store.flush()
    with pytest.raises(CacheError, match="No space left"):  # tried again, and still full
        store.flush()
    np.testing.assert_array_equal(store.load(info, "v").values, np.arange(3))  # still served to the run that made it
    store.save(key("b"), _value(4), {})  # the failure was said: this save goes on, and waits with 'a'
    with pytest.raises(CacheError, match="No space left"):
        store.flush()
    store.save(key("x"), _value(1), {})
    store._queue.join()  # the writer failed on 'x' ...
    with pytest.raises(CacheError, match="No space left"):  # ... which the next save says
        store.save(key("y"), _value(2), {})
    disk.fails = None  # room again
    store.save(key("c"), _value(5), {})
    store.flush()
    assert {e.key for e in disk.entries()} == {key("a"), key("b"), key("x"), key("c")}  # 'y' was refused
    store.close()


def test_an_entry_saved_but_never_handed_to_the_writer_is_written_by_the_next_flush(tmp_path):
    disk = LocalZarrStore(tmp_path / "cache")
    store = WriteBehindStore(disk)
    store.waiting.save(key("a"), _value(3), {})  # as a save interrupted before its hand-over
    store.flush()
    assert disk.lookup(key("a")) is not None and [e.key for e in store.entries()] == [key("a")]
    store.close()


def test_a_runs_records_wait_until_its_entries_are_stored(tmp_path):
    graph = dagpipe.load_graph(
        write(
            tmp_path / "g.yaml",
            "name: g\nnodes:\n  make: {stage: toy_make, config: {n: 8}}\n  total: {stage: toy_summary, inputs: {numbers: make}}\n",
        )
    )
    cache = dagpipe.open_cache(tmp_path / "cache")
    disk = Gated(tmp_path / "cache")
    behind = WriteBehindStore(disk)
    result: dict[str, object] = {}
    run = threading.Thread(target=lambda: result.update(run=dagpipe.run(graph, cache=dataclasses.replace(cache, store=behind))))
    run.start()
    run.join(1.0)
    assert run.is_alive()  # computed, and waiting in commit for the disk
    assert cache.history.last_statuses("g") == {}
    disk.gate.set()
    run.join(30)
    assert dict(result["run"].status) == {"make": "ran", "total": "ran"}
    assert all(disk.lookup(r.key) is not None for r in result["run"].execution.infos.values())
    assert cache.history.last_statuses("g") == {"make": "ran", "total": "ran"}
    behind.close()


KILLED = """
import os, signal, sys, threading
import numpy as np
from dagpipe.cache.behind import WriteBehindStore
from dagpipe.cache.local import LocalZarrStore
from dagpipe.cache.testing import ConformanceValue, key

class Slow(LocalZarrStore):
    def save(self, k, outputs, provenance):
        if k == key("3"):
            print("writing", flush=True)
            threading.Event().wait()  # the third write never ends: the process is killed in it
        return super().save(k, outputs, provenance)

store = WriteBehindStore(Slow(sys.argv[1]))
for i in range(6):
    store.save(key(str(i)), {"v": ConformanceValue(np.full(100_000, i, np.float32))}, {})
threading.Event().wait()
"""


@pytest.mark.slow
def test_a_kill_loses_only_the_entries_still_waiting_and_every_stored_one_is_whole(tmp_path):
    script = write(tmp_path / "killed.py", KILLED)
    process = subprocess.Popen([sys.executable, str(script), str(tmp_path / "cache")], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        assert process.stdout.readline() == "writing\n"
    finally:
        os.kill(process.pid, signal.SIGKILL)
        process.wait()
    store = LocalZarrStore(tmp_path / "cache")
    stored = {e.key for e in store.entries()}
    assert stored == {key(str(i)) for i in range(3)}  # written before the kill; 3 was being written, 4 and 5 waited
    for i in range(3):
        np.testing.assert_array_equal(store.load(store.lookup(key(str(i))), "v").values, np.full(100_000, i, np.float32))
    again = WriteBehindStore(store)  # the next run computes the rest, under the same keys
    again.save(key("4"), _value(2), {})
    again.close()
    assert store.lookup(key("4")) is not None


def test_a_run_whose_entries_cannot_be_stored_says_its_outputs_are_written(tmp_path):
    graph = dagpipe.load_graph(
        write(
            tmp_path / "g.yaml",
            "name: g\nnodes:\n  make: {stage: toy_make, config: {n: 8}}\noutputs: [make]\n",  # its one write fails behind it
        )
    )
    disk = Gated(tmp_path / "cache")
    disk.fails = OSError(28, "No space left on device")
    disk.gate.set()
    behind = WriteBehindStore(disk)
    cache = dataclasses.replace(dagpipe.open_cache(tmp_path / "cache"), store=behind)
    with pytest.raises(CacheError, match=r"the outputs are written to .*out, but the cache could not store this run's entries: .*No space"):
        dagpipe.run(graph, cache=cache, out_dir=tmp_path / "out")
    assert (tmp_path / "out" / "run.json").is_file() and cache.history.last_statuses("g") == {}
