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

from dagpipe.cache.objects import MANIFEST, ObjectStore
from dagpipe.cache.testing import ConformanceValue, StoreConformance, key
from dagpipe.cli import main
from dagpipe.errors import CorruptEntry, InputError
from tests.conftest import ROOT, write


@pytest.fixture(scope="module")
def s3():
    """An S3 endpoint on loopback (moto's server: the S3 protocol over HTTP), its credentials in the environment."""
    moto_server = pytest.importorskip("moto.server")
    logging.getLogger("werkzeug").setLevel(logging.ERROR)
    server = moto_server.ThreadedMotoServer(ip_address="127.0.0.1", port=0)
    server.start()
    host, port = server.get_host_and_port()
    env = {
        "AWS_ACCESS_KEY_ID": "testing",
        "AWS_SECRET_ACCESS_KEY": "testing",
        "AWS_DEFAULT_REGION": "us-east-1",
        "AWS_ENDPOINT_URL": f"http://{host}:{port}",
    }
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    import boto3  # moto's own dependency: buckets are made by their owners, not by dagpipe

    boto3.client("s3").create_bucket(Bucket="dagpipe-test")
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


def _paths(store, prefix=""):
    import obstore

    return [meta["path"] for batch in obstore.list(store.store, prefix) for meta in batch]


def _read(store, path):
    import obstore

    return bytes(obstore.get(store.store, path).bytes())


def _put(store, path, data):
    import obstore

    obstore.put(store.store, path, data)


class TestCommitProtocol:
    def test_a_writer_killed_before_its_manifest_leaves_nothing_a_reader_accepts(self, tmp_path, monkeypatch):
        store = ObjectStore(f"memory://{tmp_path.name}/c")

        def killed(key, manifest):
            raise KeyboardInterrupt  # the process dies between its objects and its manifest

        monkeypatch.setattr(store, "_commit", killed)
        with pytest.raises(KeyboardInterrupt):
            store.save(key("k"), _value(), {})
        monkeypatch.undo()
        assert store.lookup(key("k")) is None and list(store.entries()) == []
        # its objects are a stale write, removed by gc once older than the grace period (never before)
        assert store.stale_writes(older_than_s=3600) == [] and len(store.stale_writes(older_than_s=0)) == 1
        store.gc(partial_age_s=0)
        assert store.stale_writes(older_than_s=0) == []

    def test_two_writers_of_a_key_both_succeed_and_the_first_entry_stands(self, tmp_path):
        store = ObjectStore(f"memory://{tmp_path.name}/c")
        first = store.save(key("k"), _value(), {"run": 1})
        second = store.save(key("k"), _value(), {"run": 2})
        assert first.created and not second.created
        # the manifest is created if absent: the entry a reader may already hold is never replaced under it
        info = store.lookup(key("k"))
        assert info.provenance["run"] == 1 and info.provenance["writer"] == first.provenance["writer"] == second.provenance["writer"]
        np.testing.assert_array_equal(store.load(info, "v").values, np.arange(4))
        assert store.stale_writes(older_than_s=0) == []  # the second writer removed its own objects

    def test_without_conditional_writes_the_last_writer_wins_and_never_mixes(self, tmp_path):
        store = ObjectStore(f"memory://{tmp_path.name}/c")
        store._conditional = False  # a service without If-None-Match: the protocol before it
        first = store.save(key("k"), _value(), {"run": 1})
        second = store.save(key("k"), _value(), {"run": 2})
        assert first.created and not second.created
        info = store.lookup(key("k"))
        assert info.provenance["run"] == 2 and info.provenance["writer"] == second.provenance["writer"] != first.provenance["writer"]
        np.testing.assert_array_equal(store.load(info, "v").values, np.arange(4))
        assert len(store.stale_writes(older_than_s=0)) == 1  # the first writer's objects, now unnamed

    def test_a_damaged_manifest_is_replaced_by_the_next_writer(self, tmp_path):
        store = ObjectStore(f"memory://{tmp_path.name}/c")
        store.save(key("k"), _value(), {"run": 1})
        _put(store, f"{store._entry(key('k'))}/{MANIFEST}", b"{not json")
        again = store.save(key("k"), _value(), {"run": 2})
        assert again.created and store.lookup(key("k")).provenance["run"] == 2

    def test_damaged_objects_are_corrupt_not_wrong(self, tmp_path):
        store = ObjectStore(f"memory://{tmp_path.name}/c")
        info = store.save(key("k"), _value(1000), {})
        chunk = next(p for p in _paths(store) if p.endswith("/c/0"))
        _put(store, chunk, _read(store, chunk)[:-7])
        with pytest.raises(CorruptEntry):
            store.load(store.lookup(key("k")), "v")
        assert store.verify(key("k")) is not None
        manifest = next(p for p in _paths(store) if p.endswith(MANIFEST))
        _put(store, manifest, b"{not json")
        with pytest.raises(CorruptEntry, match="broken manifest"):
            store.lookup(info.key)

    def test_gc_by_age_spares_what_was_just_written(self, tmp_path):
        store = ObjectStore(f"memory://{tmp_path.name}/c")
        store.save(key("old"), _value(), {})
        manifest = f"{store._entry(key('old'))}/{MANIFEST}"
        record = json.loads(_read(store, manifest))
        _put(store, manifest, json.dumps({**record, "written_at": record["written_at"] - 7200}).encode())
        store.save(key("new"), _value(), {})
        removed, _ = store.gc(max_age_s=60, max_bytes=0)
        assert [e.key for e in removed] == [key("old")] and store.lookup(key("new")) is not None


@pytest.mark.parametrize("conditional", ["etag", "disabled"])
def test_two_writers_on_s3_with_and_without_conditional_writes(s3, tmp_path, monkeypatch, conditional):
    """The loopback S3 server honours If-None-Match: the first manifest stands; told the service has no
    conditional PUT (AWS_CONDITIONAL_PUT=disabled), the store finds out on its first commit and goes on
    with the last writer winning."""
    monkeypatch.setenv("AWS_CONDITIONAL_PUT", conditional)
    store = ObjectStore(f"s3://dagpipe-test/{tmp_path.name}-{conditional}")
    first = store.save(key("k"), _value(), {"run": 1})
    second = store.save(key("k"), _value(), {"run": 2})
    assert first.created and not second.created
    info = store.lookup(key("k"))
    assert info.provenance["run"] == (1 if conditional == "etag" else 2)
    assert store._conditional == (conditional == "etag")
    np.testing.assert_array_equal(store.load(info, "v").values, np.arange(4))
    assert len(store.stale_writes(older_than_s=0)) == (0 if conditional == "etag" else 1)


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


@pytest.mark.slow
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
    listed = subprocess.run(
        [sys.executable, "-m", "dagpipe", "cache", "verify", "--cache", "s3://dagpipe-test/runs", "--json"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=env,
    )
    assert listed.returncode == 0, listed.stderr
    # nothing of the credentials in what the cache holds
    store = ObjectStore("s3://dagpipe-test/runs")
    assert all(s3["AWS_SECRET_ACCESS_KEY"].encode() not in _read(store, p) for p in _paths(store) if p.endswith(".json"))


class TestLayeredCache:
    def test_reads_fall_through_and_are_kept_writes_go_to_both(self, tmp_path):
        import dagpipe
        from dagpipe.cache import Cache

        graph = dagpipe.load_graph(write(tmp_path / "g.yaml", GRAPH))
        remote = f"memory://{tmp_path.name}/remote"
        first = dagpipe.run(graph, cache=Cache.layered(tmp_path / "one", remote))
        assert set(first.status.values()) == {"ran"}
        assert len(list(ObjectStore(remote).entries())) == 3  # written to the remote too
        # another machine: its own empty directory, the same remote
        other = Cache.layered(tmp_path / "two", remote)
        again = dagpipe.run(graph, cache=other)
        assert set(again.status.values()) == {"cached"} and again.metrics == first.metrics
        # what the run read (the metrics it exports) is kept locally; a plan copies nothing
        assert len(list(other.store.local.entries())) == 1
        planner = Cache.layered(tmp_path / "four", remote)
        assert {r.status for r in dagpipe.plan(graph, planner)} == {"cached"} and list(planner.store.local.entries()) == []
        # a remote entry damaged: a miss there, recomputed and stored again
        broken = next(p for p in _paths(ObjectStore(remote)) if p.endswith(MANIFEST))
        _put(ObjectStore(remote), broken, b"{}")
        third = dagpipe.run(graph, cache=Cache.layered(tmp_path / "three", remote))
        assert "ran" in third.status.values() and third.metrics == first.metrics

    @pytest.mark.slow
    def test_push_and_pull_what_a_graph_needs(self, s3, tmp_path, capsys):
        graph = write(tmp_path / "g.yaml", GRAPH)
        other = write(tmp_path / "other.yaml", GRAPH.replace("factor: 3", "factor: 5").replace("name: remote", "name: other"))
        remote = "s3://dagpipe-test/pushed"
        for g in (graph, other):
            assert main(["run", str(g), "--cache", str(tmp_path / "here"), "--out", str(tmp_path / "out"), "-q"]) == 0
        assert main(["cache", "push", "--cache", str(tmp_path / "here"), "--remote", remote, "--graph", str(graph), "--json"]) == 0
        assert json.loads(capsys.readouterr().out)["copied"] == 3
        assert len(list(ObjectStore(remote).entries())) == 3  # the other graph's own entries stayed here
        assert main(["cache", "pull", "--cache", str(tmp_path / "there"), "--remote", remote, "--graph", str(graph), "--json"]) == 0
        assert json.loads(capsys.readouterr().out)["copied"] == 3
        assert main(["run", str(graph), "--cache", str(tmp_path / "there"), "--out", str(tmp_path / "out2"), "--json", "-q"]) == 0
        assert {s["status"] for s in json.loads(capsys.readouterr().out)["stages"]} == {"cached"}
        # pushing again copies nothing; all of the local cache goes without --graph
        assert main(["cache", "push", "--cache", str(tmp_path / "here"), "--remote", remote, "--json"]) == 0
        assert json.loads(capsys.readouterr().out) == {"action": "push", "copied": 2, "present": 3, "to": remote}


FRAMES = """
name: shared_nothing
nodes:
  make: {stage: toy_make, config: {sizes: [8, 16, 24, 32, 40, 48]}}
  scale: {stage: toy_scale, inputs: {numbers: make}, config: {factor: 2, delay_s: 0.2}}
  metrics: {stage: toy_summary, inputs: {numbers: scale}}
"""


@pytest.mark.slow
def test_dask_workers_that_share_only_the_object_store(s3, tmp_path):
    """Two workers, each in its own empty directory with its own state directory: the object store is the
    only thing they and the driver have in common."""
    pytest.importorskip("distributed")
    from distributed import LocalCluster

    graph = write(tmp_path / "frames.yaml", FRAMES)
    base_env = {**os.environ, **s3, "PYTHONPATH": str(ROOT), "DAGPIPE_PLUGINS": "tests.toy_stages"}
    with LocalCluster(n_workers=0, host="127.0.0.1", dashboard_address=None) as cluster:
        workers = []
        for k in range(2):
            home = tmp_path / f"worker{k}"
            (home / "cwd").mkdir(parents=True)
            env = {**base_env, "DAGPIPE_STATE": str(home / "state"), "DAGPIPE_CACHE": str(home / "never")}
            workers.append(
                subprocess.Popen(
                    [
                        sys.executable,
                        "-m",
                        "distributed.cli.dask_worker",
                        cluster.scheduler_address,
                        "--nthreads",
                        "1",
                        "--no-dashboard",
                        "--name",
                        f"w{k}",
                    ],
                    cwd=home / "cwd",
                    env=env,
                    stdout=subprocess.DEVNULL,
                    stderr=subprocess.DEVNULL,
                )
            )
        try:
            from distributed import Client

            with Client(cluster.scheduler_address) as client:
                client.wait_for_workers(2, timeout=60)
            driver = {**base_env, "DAGPIPE_STATE": str(tmp_path / "driver-state")}
            proc = subprocess.run(
                [
                    sys.executable,
                    "-m",
                    "dagpipe",
                    "run",
                    str(graph),
                    "--executor",
                    "dask",
                    "--scheduler",
                    cluster.scheduler_address,
                    "--cache",
                    "s3://dagpipe-test/shared",
                    "--out",
                    str(tmp_path / "out"),
                    "--json",
                    "-q",
                ],
                capture_output=True,
                text=True,
                cwd=tmp_path,
                env=driver,
                timeout=300,
            )
        finally:
            for worker in workers:
                worker.terminate()
                worker.wait(timeout=30)
    assert proc.returncode == 0, proc.stderr[-3000:]
    frames = json.loads(proc.stdout)["frames"]
    assert len(frames) == 6 and all(f["status"] == "ok" for f in frames)
    for k in range(2):
        home = tmp_path / f"worker{k}"
        assert list((home / "cwd").iterdir()) == [] and not (home / "never").exists()  # no cache of their own anywhere
    # a worker reads and writes entries in the object store only: it keeps nothing of its own on disk
    assert not any((tmp_path / f"worker{k}" / "state").exists() for k in range(2))
    # the same outputs, bit for bit, as the local executor's
    local = subprocess.run(
        [
            sys.executable,
            "-m",
            "dagpipe",
            "run",
            str(graph),
            "--cache",
            str(tmp_path / "local-cache"),
            "-q",
            "--out",
            str(tmp_path / "out-local"),
        ],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        env=driver,
        timeout=300,
    )
    assert local.returncode == 0, local.stderr
    from tests.dagpipe.execution.test_executors import frame_digests

    assert frame_digests(tmp_path / "out") == frame_digests(tmp_path / "out-local") != {}
    # the entries are in the object store, and a local run finds every one of them there
    again = subprocess.run(
        [
            sys.executable,
            "-m",
            "dagpipe",
            "run",
            str(graph),
            "--cache",
            "s3://dagpipe-test/shared",
            "--json",
            "-q",
            "--out",
            str(tmp_path / "out2"),
        ],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        env=driver,
        timeout=300,
    )
    assert again.returncode == 0 and all(f["cached"] == 3 and f["ran"] == 0 for f in json.loads(again.stdout)["frames"])


BIG = GRAPH.replace("name: remote", "name: big").replace("n: 1000}", "n: 10000000}")


@pytest.mark.slow
def test_a_writer_killed_mid_entry_on_s3_leaves_nothing_accepted(s3, tmp_path):
    import signal
    import time

    graph = write(tmp_path / "big.yaml", BIG)
    url = "s3://dagpipe-test/killed"
    env = {**os.environ, **s3, "DAGPIPE_STATE": str(tmp_path / "state")}
    command = [sys.executable, "-m", "dagpipe", "run", str(graph), "--cache", url, "-q", "--out", str(tmp_path / "out")]
    writer = subprocess.Popen(command, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    watcher = ObjectStore(url)
    deadline = time.time() + 120
    try:
        while time.time() < deadline and writer.poll() is None:  # the first objects of an entry, before its manifest: kill -9 there
            if any("/w-" in p for p in _paths(watcher)):
                break
            time.sleep(0.02)
        writer.send_signal(signal.SIGKILL)
    finally:
        writer.wait(timeout=60)
    assert writer.returncode == -signal.SIGKILL
    store = ObjectStore(url)
    assert all(store.verify(e.key) is None for e in store.entries())  # whatever is visible is whole
    again = subprocess.run([*command, "--json"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stderr
    assert json.loads(again.stdout)["metrics"]["mean"] == pytest.approx(
        3 * float(np.random.default_rng(0).standard_normal(10_000_000).astype(np.float32).mean()), rel=1e-3
    )


@pytest.mark.slow
def test_two_concurrent_runs_on_one_remote(s3, tmp_path):
    graph = write(tmp_path / "g.yaml", GRAPH)
    command = [sys.executable, "-m", "dagpipe", "run", str(graph), "--cache", "s3://dagpipe-test/concurrent", "--json", "-q"]
    procs = [
        subprocess.Popen(
            [*command, "--out", str(tmp_path / f"out{k}")],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env={**os.environ, **s3, "DAGPIPE_STATE": str(tmp_path / f"state{k}")},
        )
        for k in range(2)
    ]
    results = [p.communicate(timeout=300) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [e for _, e in results]
    metrics = [json.loads(out)["metrics"] for out, _ in results]
    assert metrics[0] == metrics[1]
    store = ObjectStore("s3://dagpipe-test/concurrent")
    assert len(list(store.entries())) == 3 and all(store.verify(e.key) is None for e in store.entries())


class TestFailuresOfTheStorage:
    def test_a_network_error_is_an_error_to_retry_not_damage(self, tmp_path, monkeypatch):
        from dagpipe.cache.layered import LayeredStore
        from dagpipe.cache.local import LocalZarrStore
        from dagpipe.errors import CacheError

        remote = ObjectStore(f"memory://{tmp_path.name}/r")
        remote.save(key("k"), _value(100), {})
        layered = LayeredStore(LocalZarrStore(tmp_path / "local"), remote)
        info = layered.lookup(key("k"))
        from zarr.storage import ObjectStore as ZarrObjectStore

        real = ZarrObjectStore.get

        async def flaky(self, key, *args, **kwargs):  # the service drops the connection while a chunk is read
            if key.endswith("c/0"):
                raise ConnectionResetError("connection reset by peer")
            return await real(self, key, *args, **kwargs)

        monkeypatch.setattr(ZarrObjectStore, "get", flaky)
        with pytest.raises(CacheError, match="ConnectionResetError"):
            layered.load(info, "v")
        with pytest.raises(CacheError):
            remote.verify(key("k"))
        monkeypatch.undo()
        assert remote.verify(key("k")) is None  # still whole, nothing deleted

    def test_a_damaged_local_copy_never_costs_the_remote_one(self, tmp_path):
        import dagpipe
        from dagpipe.cache import Cache

        graph = dagpipe.load_graph(write(tmp_path / "g.yaml", GRAPH))
        remote = f"memory://{tmp_path.name}/r"
        cache = Cache.layered(tmp_path / "local", remote)
        first = dagpipe.run(graph, cache=cache)
        for chunk in (tmp_path / "local" / "entries").rglob("c/0"):
            chunk.write_bytes(chunk.read_bytes()[:-3])
        again = dagpipe.run(graph, cache=Cache.layered(tmp_path / "local", remote))
        assert again.metrics == first.metrics
        assert len(list(ObjectStore(remote).entries())) == 3 and all(
            ObjectStore(remote).verify(e.key) is None for e in ObjectStore(remote).entries()
        )

    def test_gc_retires_and_a_reader_that_found_the_entry_still_reads_it(self, tmp_path):
        store = ObjectStore(f"memory://{tmp_path.name}/c")
        store.save(key("k"), _value(), {})
        manifest = f"{store._entry(key('k'))}/{MANIFEST}"
        record = json.loads(_read(store, manifest))
        _put(store, manifest, json.dumps({**record, "written_at": record["written_at"] - 7200}).encode())
        found = store.lookup(key("k"))  # a run found it ...
        removed, _ = store.gc(max_age_s=60)  # ... and another process collects
        assert [e.key for e in removed] == [key("k")] and store.lookup(key("k")) is None
        np.testing.assert_array_equal(store.load(found, "v").values, np.arange(4))  # the objects outlive the grace period
        store.gc(partial_age_s=3600)
        np.testing.assert_array_equal(store.load(found, "v").values, np.arange(4))
        store.gc(partial_age_s=0)  # after it: gone
        with pytest.raises(CorruptEntry):
            store.load(found, "v")

    def test_an_unreadable_manifest_keeps_its_entry_whole(self, tmp_path):
        store = ObjectStore(f"memory://{tmp_path.name}/c")
        store.save(key("k"), _value(), {})
        _put(store, f"{store._entry(key('k'))}/{MANIFEST}", b"{not json")
        assert store.stale_writes(older_than_s=0) == []

    def test_a_manifest_whose_objects_are_gone_is_corrupt(self, tmp_path):
        store = ObjectStore(f"memory://{tmp_path.name}/c")
        info = store.save(key("k"), _value(), {})
        store._remove("removing", _paths(store, f"{store._entry(key('k'))}/{info.provenance['writer']}"))
        with pytest.raises(CorruptEntry, match="objects that are missing"):
            store.lookup(key("k"))

    @pytest.mark.parametrize(
        "url, message",
        [
            ("file://mycache", "absolute directory"),
            ("s3://", "no bucket"),
            ("s3:///nobucket", "no bucket right after s3://"),
            ("memory://", "no name"),
            ("s3://bucket/prefix?versionId=1", "without '?'"),
        ],
    )
    def test_urls_that_would_put_the_cache_elsewhere_are_refused(self, url, message):
        from dagpipe.cache import open_cache

        with pytest.raises(InputError, match=message):
            open_cache(url)

    def test_file_urls_name_the_local_store(self, tmp_path):
        from dagpipe.cache import open_cache

        assert open_cache(f"FILE://{tmp_path}/c").root == (tmp_path / "c").absolute()

    def test_a_missing_bucket_is_one_clear_error(self, s3, capsys):
        assert main(["cache", "ls", "--cache", "s3://no-such-bucket-here/x"]) != 0
        error = capsys.readouterr().err
        assert "the bucket 'no-such-bucket-here' does not exist" in error and "Traceback" not in error


def test_an_endpoint_that_does_not_answer_is_said_at_once(monkeypatch, capsys):
    import time

    monkeypatch.setenv("AWS_ENDPOINT_URL", "http://127.0.0.1:1")
    monkeypatch.setenv("AWS_ACCESS_KEY_ID", "test")
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "test")
    start = time.monotonic()
    assert main(["cache", "ls", "--cache", "s3://some-bucket/x"]) != 0
    error = capsys.readouterr().err
    assert time.monotonic() - start < 5
    assert "endpoint http://127.0.0.1:1 (AWS_ENDPOINT_URL) does not answer" in error and "bucket" not in error.split("answer")[0]


@pytest.mark.slow
def test_a_remote_behind_a_remote_is_refused(tmp_path):
    from dagpipe.cache import open_cache

    with pytest.raises(InputError, match="give --cache a directory"):
        open_cache(f"memory://{tmp_path.name}/a", remote=f"memory://{tmp_path.name}/b")
