"""The cache on object storage: the store conformance tests on memory:// and on a real S3 endpoint (moto's
server on loopback), the commit protocol without rename, URLs without credentials, and runs through it."""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys

import numpy as np
import pytest

from dagpipe._object_store import MANIFEST, ObjectStore
from dagpipe.errors import CorruptEntry, InputError
from dagpipe.testing import ConformanceValue, StoreConformance, key
from tests.conftest import ROOT, write


@pytest.fixture(scope="module")
def s3():
    """An S3 endpoint on loopback (moto's server: the S3 protocol over HTTP), its credentials in the environment."""
    moto_server = pytest.importorskip("moto.server")
    pytest.importorskip("s3fs")
    logging.getLogger("werkzeug").setLevel(logging.ERROR)
    server = moto_server.ThreadedMotoServer(ip_address="127.0.0.1", port=0)
    server.start()
    host, port = server.get_host_and_port()
    env = {"AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing", "AWS_DEFAULT_REGION": "us-east-1",
           "AWS_ENDPOINT_URL": f"http://{host}:{port}"}
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    import s3fs

    s3fs.S3FileSystem.clear_instance_cache()
    s3fs.S3FileSystem().mkdir("dagpipe-test")
    yield env
    for k, v in saved.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v
    server.stop()


class TestMemoryObjectStore(StoreConformance):
    def make_store(self, tmp_path, *, read_only=False):
        return ObjectStore(f"memory://{tmp_path.name}/cache", read_only=read_only)


class TestS3ObjectStore(StoreConformance):
    @pytest.fixture(autouse=True)
    def _endpoint(self, s3):
        self.env = s3

    def make_store(self, tmp_path, *, read_only=False):
        return ObjectStore(f"s3://dagpipe-test/{tmp_path.name}", read_only=read_only)


def _value(n=4):
    return {"v": ConformanceValue(np.arange(n, dtype=np.float32))}


class TestCommitProtocol:
    def test_a_writer_killed_before_its_manifest_leaves_nothing_a_reader_accepts(self, tmp_path, monkeypatch):
        store = ObjectStore(f"memory://{tmp_path.name}/c")

        def killed(path, value, **kwargs):
            raise KeyboardInterrupt  # the process dies between its objects and its manifest

        monkeypatch.setattr(store.fs, "pipe_file", killed)
        with pytest.raises(KeyboardInterrupt):
            store.save(key("k"), _value(), {})
        monkeypatch.undo()
        assert store.lookup(key("k")) is None and list(store.entries()) == []
        # its objects are a stale write, removed by gc once older than the grace period (never before)
        assert store.stale_writes(older_than_s=3600) == [] and len(store.stale_writes(older_than_s=0)) == 1
        store.gc(partial_age_s=0)
        assert store.stale_writes(older_than_s=0) == []

    def test_two_writers_of_a_key_both_succeed_and_never_mix(self, tmp_path):
        store = ObjectStore(f"memory://{tmp_path.name}/c")
        first = store.save(key("k"), _value(), {"run": 1})
        second = store.save(key("k"), _value(), {"run": 2})
        assert first.created and not second.created
        info = store.lookup(key("k"))
        assert info.provenance["run"] == 2 and info.provenance["writer"] == second.provenance["writer"] != first.provenance["writer"]
        np.testing.assert_array_equal(store.load(info, "v").values, np.arange(4))
        assert len(store.stale_writes(older_than_s=0)) == 1  # the first writer's objects, now unnamed

    def test_damaged_objects_are_corrupt_not_wrong(self, tmp_path):
        store = ObjectStore(f"memory://{tmp_path.name}/c")
        info = store.save(key("k"), _value(1000), {})
        chunk = next(p for p in store.fs.find(store.root) if p.endswith("/c/0"))
        store.fs.pipe_file(chunk, store.fs.cat_file(chunk)[:-7])
        with pytest.raises(CorruptEntry):
            store.load(store.lookup(key("k")), "v")
        assert store.verify(key("k")) is not None
        manifest = next(p for p in store.fs.find(store.root) if p.endswith(MANIFEST))
        store.fs.pipe_file(manifest, b"{not json")
        with pytest.raises(CorruptEntry, match="broken manifest"):
            store.lookup(info.key)

    def test_gc_by_age_spares_what_was_just_written(self, tmp_path):
        store = ObjectStore(f"memory://{tmp_path.name}/c")
        store.save(key("old"), _value(), {})
        manifest = f"{store._entry(key('old'))}/{MANIFEST}"
        record = json.loads(store.fs.cat_file(manifest))
        store.fs.pipe_file(manifest, json.dumps({**record, "written_at": record["written_at"] - 7200}).encode())
        store.save(key("new"), _value(), {})
        removed, _ = store.gc(max_age_s=60, max_bytes=0)
        assert [e.key for e in removed] == [key("old")] and store.lookup(key("new")) is not None


def test_a_url_with_credentials_is_refused_without_repeating_them(capsys):
    with pytest.raises(InputError) as caught:
        ObjectStore("s3://AKIAEXAMPLE:s3cr3t@bucket/cache")
    assert "s3cr3t" not in str(caught.value) and "AKIAEXAMPLE" not in str(caught.value) and "credentials" in str(caught.value)


GRAPH = """
name: remote
nodes:
  make: {stage: toy_make, config: {n: 1000}}
  scale: {stage: toy_scale, inputs: {numbers: make}, config: {factor: 3}}
  metrics: {stage: toy_boxes, inputs: {numbers: scale}}
outputs: [metrics]
"""


def test_runs_through_an_s3_cache_from_fresh_processes(s3, tmp_path):
    graph = write(tmp_path / "g.yaml", GRAPH)
    env = {**os.environ, **s3, "DAGPIPE_STATE": str(tmp_path / "state")}
    command = [sys.executable, "-m", "dagpipe", "run", str(graph), "--cache", "s3://dagpipe-test/runs", "--json", "-q"]
    first = subprocess.run([*command, "--out", str(tmp_path / "a")], capture_output=True, text=True, cwd=ROOT, env=env)
    assert first.returncode == 0, first.stderr
    second = subprocess.run([*command, "--out", str(tmp_path / "b")], capture_output=True, text=True, cwd=ROOT, env=env)
    assert second.returncode == 0, second.stderr
    ran = [s["status"] for s in json.loads(first.stdout)["stages"]]
    again = [s["status"] for s in json.loads(second.stdout)["stages"]]
    assert ran == ["ran"] * 3 and again == ["cached"] * 3
    assert json.loads(first.stdout)["metrics"] == json.loads(second.stdout)["metrics"]
    listed = subprocess.run([sys.executable, "-m", "dagpipe", "cache", "verify", "--cache", "s3://dagpipe-test/runs", "--json"],
                            capture_output=True, text=True, cwd=ROOT, env=env)
    assert listed.returncode == 0, listed.stderr
    # nothing of the credentials in what the cache holds
    import s3fs

    fs = s3fs.S3FileSystem()
    assert all(s3["AWS_SECRET_ACCESS_KEY"].encode() not in fs.cat_file(p) for p in fs.find("dagpipe-test/runs") if p.endswith(".json"))
