from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from dagpipe.model.hashing import canonical_json, digest_json, digest_value, is_digest
from tests.toy_stages import Numbers, Summary

SNIPPET = """
import numpy as np
from dagpipe.model.hashing import digest_value, digest_json
from tests.toy_stages import Numbers
a = np.arange(12, dtype=np.float32).reshape(3, 4)
print(digest_value(a), digest_value(Numbers(a)), digest_json({"b": 1, "a": [1.5, None]}))
"""


class TestDigests:
    @pytest.mark.slow
    def test_same_across_processes(self):
        runs = [subprocess.run([sys.executable, "-c", SNIPPET], capture_output=True, text=True, check=True).stdout for _ in range(2)]
        assert runs[0] == runs[1]
        a = np.arange(12, dtype=np.float32).reshape(3, 4)
        assert runs[0].split() == [digest_value(a), digest_value(Numbers(a)), digest_json({"a": [1.5, None], "b": 1})]

    def test_one_element_dtype_and_shape_change_the_digest(self):
        a = np.arange(12, dtype=np.float32).reshape(3, 4)
        b = a.copy()
        b[2, 3] = np.nextafter(b[2, 3], np.float32(100))
        digests = {
            digest_value(a),
            digest_value(b),
            digest_value(a.astype(np.float64)),
            digest_value(a.reshape(4, 3)),
            digest_value(a.reshape(12)),
        }
        assert len(digests) == 5
        assert all(is_digest(d) for d in digests)

    def test_views_hash_like_copies(self):
        a = np.arange(20, dtype=np.int16).reshape(4, 5)
        view = a[:, 1:4]
        assert not view.flags.c_contiguous
        assert digest_value(view) == digest_value(view.copy())

    def test_config_key_order_does_not_matter(self):
        assert digest_json({"x": 1, "y": {"b": 2, "a": 3}}) == digest_json({"y": {"a": 3, "b": 2}, "x": 1})
        assert canonical_json({"b": 1, "a": 2}) == '{"a":2,"b":1}'

    def test_data_values(self):
        a = np.ones(4, np.float32)
        assert digest_value(Numbers(a)) == digest_value(Numbers(a.copy()))
        assert digest_value(Numbers(a)) != digest_value(Numbers(a * 2))
        assert digest_value(Summary({"x": 1})) != digest_value(Summary({"x": 2}))

    @pytest.mark.parametrize("value", [np.zeros((0, 3), np.float32), np.array(True), np.zeros((2, 0, 5), bool)])
    def test_empty_and_scalar_arrays(self, value):
        assert is_digest(digest_value(value))


def _remembered(tmp_path, name: str, content: bytes):
    """A file, a memo folder, and the file's digest as a run that succeeded leaves it remembered there."""
    from dagpipe.model.hashing import FileDigests

    memo, data = tmp_path / "memo", tmp_path / name
    data.write_bytes(content)
    digests = FileDigests(memo)
    digest = digests.digest(data)
    digests.flush()
    return memo, data, digest


class TestFileDigestMemo:
    """The digest memo of input files never gives the digest of content the file no longer has."""

    def test_an_edit_of_the_same_size_with_its_mtime_restored_is_read_again(self, tmp_path):
        import os
        import time

        from dagpipe.model.hashing import FileDigests

        memo, data, before = _remembered(tmp_path, "masks.json", b'{"ids": [1, 2, 3]}')
        assert FileDigests(memo).digest(data) == before  # remembered: the same file, unchanged
        stamp = data.stat()
        time.sleep(0.01)  # a change time the edit moves, whatever the clock's resolution
        data.write_bytes(b'{"ids": [1, 2, 4]}')  # the same size
        os.utime(data, ns=(stamp.st_atime_ns, stamp.st_mtime_ns))  # touch -r: the old modification time
        assert data.stat().st_size == stamp.st_size and data.stat().st_mtime_ns == stamp.st_mtime_ns
        after = FileDigests(memo).digest(data)
        assert after != before and after == FileDigests(None).digest(data)

    def test_a_file_replaced_by_another_is_read_again(self, tmp_path):
        import os

        from dagpipe.model.hashing import FileDigests

        memo, data, before = _remembered(tmp_path, "calib.txt", b"fx=1120")
        other = tmp_path / "other.txt"
        other.write_bytes(b"fx=1121")
        stamp = data.stat()
        os.utime(other, ns=(stamp.st_atime_ns, stamp.st_mtime_ns))
        os.replace(other, data)  # same path, size and mtime; another inode
        assert FileDigests(memo).digest(data) != before

    def test_a_memo_of_the_earlier_form_is_not_trusted(self, tmp_path):
        import json

        from dagpipe.model.hashing import FileDigests

        memo, data, true = _remembered(tmp_path, "weights.bin", b"abc")
        (entry,) = memo.iterdir()
        record = json.loads(entry.read_text())
        entry.write_text(json.dumps({"path": record["path"], "size": record["size"], "mtime_ns": record["mtime_ns"], "digest": "0" * 32}))
        assert FileDigests(memo).digest(data) == true
