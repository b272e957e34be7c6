from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from dagpipe.cache.local import LocalZarrStore
from dagpipe.cache.memory import MemoryStore
from dagpipe.cache.store import CorruptEntry, Store
from dagpipe.cache.testing import StoreConformance
from dagpipe.model.hashing import digest_json
from tests.toy_stages import Numbers

ROOT = Path(__file__).resolve().parents[3]


def key(text: str) -> str:
    return digest_json(text)


class TestLocalZarrStore(StoreConformance):
    def make_store(self, tmp_path: Path, *, read_only: bool = False) -> Store:
        return LocalZarrStore(tmp_path / "cache", read_only=read_only)

    def test_entry_is_a_zarr_group_with_provenance(self, tmp_path):
        import zarr

        store = self.make_store(tmp_path)
        info = store.save(key("z"), {"n": Numbers(np.arange(6, dtype=np.int64).reshape(2, 3))}, {"stage": "toy", "seconds": 0.5})
        group = zarr.open_group(str(info.path), mode="r")
        meta = group.attrs["dagpipe"]
        assert meta["provenance"]["stage"] == "toy" and meta["format"] == 2
        # one uint8 array per output; the record says where each of its arrays lies
        ((name, dtype, shape, offset, nbytes, bits),) = meta["outputs"]["n"]["arrays"]
        packed = group["n"][...]
        assert (name, shape, bits) == ("n.values", [2, 3], False) and packed.dtype == np.uint8
        values = np.frombuffer(packed[offset : offset + nbytes].tobytes(), dtype=dtype).reshape(shape)
        np.testing.assert_array_equal(values, np.arange(6).reshape(2, 3))

    def test_many_arrays_of_an_output_pack_into_one_with_bools_as_bits(self, tmp_path):
        from dagpipe.model.data import Data
        from tests.toy_stages import Crops

        rng = np.random.default_rng(3)
        crops = Crops(
            tuple(rng.random((7, 5 + k)) < 0.3 for k in range(9)), tuple(rng.random((3, k + 1)).astype(np.float32) for k in range(9))
        )
        store = self.make_store(tmp_path)
        info = store.save(key("p"), {"crops": crops}, {})
        table = info.outputs["crops"]["arrays"]
        assert len(table) == 18 and all(row[3] % 16 == 0 for row in table)
        assert sum(row[4] for row in table if row[5]) < sum(m.size for m in crops.masks) / 4  # bits, not bytes
        back = store.load(info, "crops")
        assert isinstance(back, Data) and all(np.array_equal(a, b) for a, b in zip(back.masks, crops.masks))
        assert all(a.dtype == np.float32 and np.array_equal(a, b) for a, b in zip(back.depths, crops.depths))

    def test_altered_chunk_is_detected_on_load(self, tmp_path):
        store = self.make_store(tmp_path)
        info = store.save(key("c"), {"n": Numbers(np.random.default_rng(0).random(1000).astype(np.float32))}, {})
        chunk = next(p for p in info.path.rglob("c/*") if p.is_file())
        data = bytearray(chunk.read_bytes())
        data[-5] ^= 0xFF
        chunk.write_bytes(bytes(data))
        info = store.lookup(key("c"))
        with pytest.raises(CorruptEntry):
            store.load(info, "n")

    def test_truncated_chunk_and_missing_array_fail_the_cheap_check(self, tmp_path):
        store = self.make_store(tmp_path)
        info = store.save(key("t"), {"n": Numbers(np.ones(1000, np.float32)), "m": Numbers(np.zeros(5, np.float32))}, {})
        chunk = next(p for p in (info.path / "n").rglob("c/*") if p.is_file())
        chunk.write_bytes(chunk.read_bytes()[:-3])
        with pytest.raises(CorruptEntry, match="bytes"):
            store.lookup(key("t"))
        for p in sorted((info.path / "m").rglob("*"), reverse=True):
            p.unlink() if p.is_file() else p.rmdir()
        (info.path / "m").rmdir()
        with pytest.raises(CorruptEntry):
            store.lookup(key("t"))

    def test_storing_over_a_damaged_entry_of_the_same_key_puts_the_new_one_in_place(self, tmp_path):
        """A writer that finds its key taken keeps the entry there only if it reads whole: a damaged one (or one
        another process is discarding) gives way, where the store used to report its damage as the new entry's."""
        store = self.make_store(tmp_path)
        first = store.save(key("d"), {"n": Numbers(np.arange(4, dtype=np.int64))}, {})
        (first.path / "n" / "zarr.json").unlink()
        with pytest.raises(CorruptEntry, match="n/zarr.json is missing"):
            store.lookup(key("d"))
        again = store.save(key("d"), {"n": Numbers(np.arange(4, dtype=np.int64))}, {})
        assert again.created
        assert np.array_equal(store.load(store.lookup(key("d")), "n").values, np.arange(4))
        whole = store.save(key("d"), {"n": Numbers(np.arange(4, dtype=np.int64))}, {})
        assert not whole.created  # an entry that reads whole stays: another process stored it first
        assert not list((tmp_path / "cache" / "tmp").glob("*.partial"))

    def test_broken_metadata(self, tmp_path):
        store = self.make_store(tmp_path)
        info = store.save(key("m"), {"n": Numbers(np.ones(3, np.float32))}, {})
        (info.path / "zarr.json").write_text("{not json")
        with pytest.raises(CorruptEntry, match="metadata"):
            store.lookup(key("m"))

    @pytest.mark.slow
    def test_writer_killed_mid_write_leaves_nothing_valid(self, tmp_path):
        root = tmp_path / "cache"
        code = (
            "import numpy as np, sys\n"
            "from dagpipe.cache.local import LocalZarrStore\n"
            "from tests.toy_stages import Numbers\n"
            "s = LocalZarrStore(sys.argv[1])\n"
            "big = {f'o{i}': Numbers(np.random.default_rng(i).random(3_000_000).astype(np.float32)) for i in range(8)}\n"
            "print('ready', flush=True)\n"
            "s.save(sys.argv[2], big, {})\n"
        )
        k = key("killed")
        for delay in (0.05, 0.2, 0.5):
            proc = subprocess.Popen([sys.executable, "-c", code, str(root), k], cwd=ROOT, stdout=subprocess.PIPE, text=True)
            assert proc.stdout.readline().strip() == "ready"
            time.sleep(delay)
            proc.send_signal(signal.SIGKILL)
            proc.wait()
            store = LocalZarrStore(root)
            info = store.lookup(k)
            if info is not None:  # the rename happened: the entry must be whole
                for port in info.outputs:
                    store.load(info, port)
                store.delete(k)
        assert LocalZarrStore(root).lookup(k) is None

    def test_gc_by_size_and_age_and_never_follows_symlinks(self, tmp_path):
        store = self.make_store(tmp_path)
        outside = tmp_path / "outside"
        outside.mkdir()
        (outside / "precious.txt").write_text("keep me")
        for i in range(4):
            store.save(key(f"g{i}"), {"n": Numbers(np.random.default_rng(i).random(20_000).astype(np.float32))}, {})
            os.utime(store.lookup(key(f"g{i}")).path, (time.time() - 100 * (4 - i),) * 2)
        shard = store.root / "entries" / "zz"
        shard.parent.mkdir(exist_ok=True)
        os.symlink(outside, shard)
        os.symlink(outside, store.root / "tmp" / f"{key('x')}.1.aa.partial")
        removed, _ = store.gc(max_bytes=2 * 85_000, partial_age_s=0)
        assert {e.key for e in removed} == {key("g0"), key("g1")}
        removed, _ = store.gc(max_age_s=150)
        assert {e.key for e in removed} == {key("g2")}
        assert (outside / "precious.txt").read_text() == "keep me"
        assert store.lookup(key("g3")) is not None


class TestMemoryStore(StoreConformance):
    shared = False  # it lives in one process

    def make_store(self, tmp_path: Path, *, read_only: bool = False) -> Store:
        return MemoryStore(read_only=read_only)


class TestCache:
    def test_a_graph_runs_on_the_memory_cache_and_writes_nothing(self, tmp_path, monkeypatch):
        import dagpipe
        from dagpipe.cache import Cache
        from tests.conftest import write
        from tests.dagpipe.model.test_graph_files import CHAIN

        monkeypatch.chdir(tmp_path)
        graph = dagpipe.load_graph(write(tmp_path / "chain.yaml", CHAIN))
        cache = Cache.memory()
        first = dagpipe.run(graph, cache=cache)
        again = dagpipe.run(graph.with_set({"scale.factor": 4}), cache=cache)
        assert set(first.status.values()) == {"ran"}
        assert again.status == {"make": "cached", "scale": "ran", "clip": "ran", "summary": "ran"}
        assert again.reports["scale"].reason == "config factor: 3.0 -> 4.0"  # the history is kept in memory too
        on_disk = dagpipe.run(graph, cache=tmp_path / "disk")
        assert first.keys == on_disk.keys and first.metrics == on_disk.metrics
        assert sorted(p.name for p in tmp_path.iterdir()) == ["chain.yaml", "disk"]

    def test_the_local_cache_pickles_as_its_directory(self, tmp_path):
        import pickle

        from dagpipe.cache import Cache

        cache = Cache.local(tmp_path / "c", read_only=True)
        copy = pickle.loads(pickle.dumps(cache))
        assert copy.root == cache.root and copy.store.read_only and copy.history.root == cache.history.root
        with pytest.raises(TypeError, match="in-memory"):
            pickle.dumps(Cache.memory())

    def test_processes_refuse_a_memory_cache(self, tmp_path):
        import dagpipe
        from dagpipe.cache import Cache
        from dagpipe.errors import DagpipeError
        from dagpipe.execution.executors import run_frames
        from dagpipe.model.dataset import Frame
        from tests.conftest import write
        from tests.dagpipe.model.test_graph_files import CHAIN

        graph = dagpipe.load_graph(write(tmp_path / "chain.yaml", CHAIN))
        with pytest.raises(DagpipeError, match="in this process.s memory"):
            run_frames([Frame("", graph)], Cache.memory(), executor="processes")


class TestCacheLocation:
    def test_a_cache_under_a_file_is_refused_before_anything_runs(self, tmp_path, capsys):
        from dagpipe.cli import main

        afile = tmp_path / "notes.txt"
        afile.write_text("x")
        graph = tmp_path / "g.yaml"
        graph.write_text("name: g\nnodes:\n  make: {stage: toy_make, config: {n: 5}}\noutputs: [make]\n")
        for cache in (afile / "sub", afile):
            code = main(["run", str(graph), "--cache", str(cache), "--out", str(tmp_path / "out")])
            captured = capsys.readouterr()
            assert code == 2 and "a file, not a folder" in captured.err and "Traceback" not in captured.err
            assert " ran " not in captured.out + captured.err
        assert afile.read_text() == "x" and not (tmp_path / "out").exists()

    def test_credentials_in_a_file_url_are_never_echoed(self, tmp_path, capsys):
        from dagpipe.cli import main

        code = main(["cache", "ls", "--cache", f"file://u:SECRET@h{tmp_path}/x", "--json"])
        captured = capsys.readouterr()
        assert code == 2 and "SECRET" not in captured.out + captured.err and "must not hold credentials" in captured.err + captured.out


def test_a_memory_url_cache_is_refused_for_worker_processes_up_front(tmp_path, capsys):
    from dagpipe.cli import main

    graph = tmp_path / "g.yaml"
    graph.write_text("name: g\nnodes:\n  make: {stage: toy_make, config: {n: 5}}\noutputs: [make]\n")
    code = main(["run", str(graph), "--cache", "memory://m", "--executor", "processes", "--workers", "2"])
    err = capsys.readouterr().err
    assert code != 0 and "lives in this process's memory" in err and "worker reported" not in err and "Traceback" not in err
