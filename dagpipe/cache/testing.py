"""Conformance tests for :class:`~dagpipe.cache.store.Store` implementations, shipped for third parties.

A store in another package proves it does what the runner relies on by
subclassing :class:`StoreConformance` in its own tests (pytest collects
the methods)::

    from dagpipe.cache.testing import StoreConformance

    class TestMyStore(StoreConformance):
        def make_store(self, tmp_path):
            return MyStore(tmp_path / "store")

``shared`` stores (worker processes open them by address) must also
pickle; set ``shared = False`` for one that lives in one process.
"""

from __future__ import annotations

import dataclasses
import pickle
from pathlib import Path
from typing import Any

import numpy as np

from dagpipe.cache.store import Store
from dagpipe.errors import CacheError
from dagpipe.model.data import Data
from dagpipe.model.hashing import digest_json

__all__ = ["StoreConformance", "ConformanceValue"]


@dataclasses.dataclass(frozen=True, eq=False)
class ConformanceValue(Data):
    """A value with arrays of several dtypes, bools and plain JSON: what stage outputs hold."""

    type_name = "dagpipe.cache.testing.ConformanceValue"
    values: np.ndarray
    crops: tuple[np.ndarray, ...] = ()
    meta: Any = None


def key(text: str) -> str:
    """A valid cache key named by ``text``."""
    return digest_json(text)


class StoreConformance:
    """What every Store must do; subclass it and give :meth:`make_store`."""

    shared = True

    def make_store(self, tmp_path: Path, *, read_only: bool = False) -> Store:
        raise NotImplementedError

    def test_miss_is_none(self, tmp_path: Path) -> None:
        assert self.make_store(tmp_path).lookup(key("absent")) is None

    def test_round_trip(self, tmp_path: Path) -> None:
        store = self.make_store(tmp_path)
        value = ConformanceValue(
            np.arange(10, dtype=np.float32),
            (np.ones((2, 3), bool), np.arange(4, dtype=np.int64)),
            {"n": 10, "x": [1, None]},
        )
        info = store.save(key("a"), {"value": value}, {"stage": "t"})
        assert info.created
        again = store.lookup(key("a"))
        assert again is not None and again.outputs == info.outputs and again.provenance["stage"] == "t"
        loaded = store.load(again, "value")
        np.testing.assert_array_equal(loaded.values, value.values)
        assert loaded.values.dtype == np.float32 and loaded.crops[0].dtype == bool and loaded.crops[0].all()
        np.testing.assert_array_equal(loaded.crops[1], np.arange(4))
        assert loaded.meta == {"n": 10, "x": [1, None]}

    def test_stored_values_do_not_follow_the_callers_arrays(self, tmp_path: Path) -> None:
        store = self.make_store(tmp_path)
        values = np.zeros(5, np.float32)
        info = store.save(key("copy"), {"v": ConformanceValue(values)}, {})
        values[:] = 7
        assert not store.load(info, "v").values.any()

    def test_empty_arrays(self, tmp_path: Path) -> None:
        store = self.make_store(tmp_path)
        info = store.save(key("e"), {"v": ConformanceValue(np.zeros((0, 4, 5), bool))}, {})
        assert store.load(info, "v").values.shape == (0, 4, 5)

    def test_second_writer_of_a_key_succeeds(self, tmp_path: Path) -> None:
        store = self.make_store(tmp_path)
        first = store.save(key("dup"), {"v": ConformanceValue(np.ones(3, np.float32))}, {})
        second = store.save(key("dup"), {"v": ConformanceValue(np.ones(3, np.float32))}, {})
        assert first.outputs == second.outputs and first.created and not second.created

    def test_delete(self, tmp_path: Path) -> None:
        store = self.make_store(tmp_path)
        store.save(key("d"), {"v": ConformanceValue(np.ones(3, np.float32))}, {})
        store.delete(key("d"))
        assert store.lookup(key("d")) is None
        store.delete(key("d"))  # twice is fine

    def test_entries_lists_what_was_saved(self, tmp_path: Path) -> None:
        store = self.make_store(tmp_path)
        for name in ("x", "y"):
            store.save(key(name), {"v": ConformanceValue(np.ones(2, np.float32))}, {"node": name})
        assert sorted(e.provenance["node"] for e in store.entries()) == ["x", "y"]

    def test_keys_must_be_digests(self, tmp_path: Path) -> None:
        import pytest  # lazy, for start-up: pytest

        store = self.make_store(tmp_path)
        with pytest.raises(ValueError):
            store.lookup("../../etc")

    def test_read_only_refuses_writes(self, tmp_path: Path) -> None:
        import pytest  # lazy, for start-up: pytest

        writable = self.make_store(tmp_path)
        writable.save(key("r"), {"v": ConformanceValue(np.ones(2, np.float32))}, {})
        store = self.make_store(tmp_path, read_only=True)
        assert store.read_only
        with pytest.raises(CacheError, match="read-only"):
            store.save(key("w"), {"v": ConformanceValue(np.ones(2, np.float32))}, {})
        with pytest.raises(CacheError, match="read-only"):
            store.delete(key("r"))

    def test_pickles_for_workers(self, tmp_path: Path) -> None:
        if not self.shared:
            return
        store = self.make_store(tmp_path)
        info = store.save(key("p"), {"v": ConformanceValue(np.arange(3, dtype=np.int32))}, {})
        copy = pickle.loads(pickle.dumps(store))
        np.testing.assert_array_equal(copy.load(copy.lookup(key("p")), "v").values, np.arange(3))
        assert info.key == key("p")
