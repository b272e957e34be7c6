"""Datasets of many frames, and their execution in a process pool and on Dask distributed.

Real Dask: a ``distributed.LocalCluster`` of worker processes, started by the
runs themselves (``--executor dask --workers 2``).
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import pytest

import dagpipe
from dagpipe.cache import open_cache, open_store
from dagpipe.cli import main
from dagpipe.errors import GraphError
from dagpipe.execution.executors import run_frames
from dagpipe.execution.hooks import Hook
from dagpipe.model.dataset import aggregate_metrics, expand_frames
from tests.conftest import ROOT, write

SMALL = [
    "--set",
    "stereo.scale=0.25",
    "--set",
    "disparity.num_disparities=48",
    "--set",
    "figures.cloud_size=[320,240]",
]

TOY = """
name: toy_frames
nodes:
  make: {stage: toy_make, config: {sizes: [8, 16, 24, 32]}}
  scale: {stage: toy_scale, inputs: {numbers: make}, config: {factor: 2}}
  step: {stage: toy_clip, inputs: {numbers: scale}}
  metrics: {stage: toy_summary, inputs: {numbers: step}}
"""


def toy(tmp_path: Path, step: str = "{stage: toy_clip, inputs: {numbers: scale}}") -> Path:
    return write(tmp_path / "toy.yaml", TOY.replace("{stage: toy_clip, inputs: {numbers: scale}}", step))


def run_cli(*args: str, cwd: Path = ROOT, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "dagpipe", *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=900,
        env=None if env is None else {**os.environ, **env},
    )


def frame_digests(out: Path) -> dict[str, dict[str, str]]:
    return {
        d.name: {k: v["digest"] for k, v in json.loads((d / ".dagpipe-outputs.json").read_text()).items()}
        for d in sorted(out.iterdir())
        if (d / ".dagpipe-outputs.json").is_file()
    }


class TestFrames:
    def test_expansion_and_aggregation(self, tmp_path):
        frames = expand_frames(dagpipe.load_graph(toy(tmp_path)))
        assert [f.name for f in frames] == ["n8", "n16", "n24", "n32"]
        assert [f.graph.nodes["make"].config.n for f in frames] == [8, 16, 24, 32]
        assert frames[0].graph.name == "toy_frames.n8" and frames[0].graph.nodes["scale"] is frames[1].graph.nodes["scale"]
        assert expand_frames(dagpipe.load_graph(ROOT / "graphs" / "v6.yaml")) is None
        summary = aggregate_metrics([{"a": 1.0, "b": True, "c": "x"}, {"a": 3}, None, {"a": float("nan")}])
        assert summary == {"a": {"mean": 2.0, "median": 2.0, "min": 1.0, "max": 3.0, "frames": 2}}

    def test_local_frames_share_nothing_but_the_cache(self, tmp_path):
        result = run_frames(expand_frames(dagpipe.load_graph(toy(tmp_path))), tmp_path / "cache", out_dir=tmp_path / "out")
        assert [f.result.metrics["count"] for f in result.frames] == [8, 16, 24, 32]
        assert result.aggregate["count"]["mean"] == 20
        again = run_frames(expand_frames(dagpipe.load_graph(toy(tmp_path))), tmp_path / "cache")
        assert all(set(f.result.status.values()) == {"cached"} for f in again.frames)

    def test_every_frame_says_its_latency_and_the_run_its_throughput(self, tmp_path, capsys):
        graph = str(toy(tmp_path))
        assert main(["run", graph, "--cache", str(tmp_path / "cache"), "--out", str(tmp_path / "out")]) == 0
        said = capsys.readouterr().err
        assert "latency: the first frame " in said and "the 3 after it " in said and "frames/s" in said
        record = json.loads((tmp_path / "out" / "dataset.json").read_text())
        latencies = [f["latency_s"] for f in record["frames"]]
        ends = [f["finished_s"] for f in record["frames"]]
        assert ends == sorted(ends) and all(0 < la <= e for la, e in zip(latencies, ends))
        timing = record["timing"]
        assert timing["frames"] == 4 and timing["first_latency_s"] == latencies[0]
        assert timing["median_latency_s"] == round(statistics.median(latencies[1:]), 3)
        assert timing["max_latency_s"] == max(latencies[1:])
        assert timing["frames_per_s"] == pytest.approx(3 / (ends[-1] - ends[0]), rel=0.01)

    def test_a_pool_runs_as_many_tasks_as_it_has_workers_and_the_loop_holds_back_the_rest(self, tmp_path):
        from dagpipe.execution.executors import open_executor

        cache = open_cache(tmp_path / "cache")
        pool = open_executor(cache, "processes", workers=3)
        try:
            assert pool.capacity == 3  # known before the pool starts (it starts on the first miss)
        finally:
            pool.close()
        assert open_executor(cache, "local").capacity is None  # inline: each task is done when submitted

    def test_the_latencies_are_the_frames_that_succeeded(self, tmp_path):
        graph = toy(tmp_path, "{stage: toy_fail, inputs: {numbers: scale}, config: {only_size: 16}}")
        result = run_frames(expand_frames(dagpipe.load_graph(graph)), tmp_path / "cache")
        ok = [f for f in result.frame_records() if f["status"] == "ok"]
        assert len(ok) == 3 and result.timing["frames"] == 3  # the failed frame ended early: not a latency
        assert result.timing["first_latency_s"] == ok[0]["latency_s"]
        assert result.timing["max_latency_s"] == max(f["latency_s"] for f in ok[1:])

    def test_plan_per_frame_and_run_refuses_a_dataset(self, tmp_path, capsys):
        graph = toy(tmp_path)
        assert main(["plan", str(graph), "--cache", str(tmp_path / "cache"), "--json"]) == 0
        planned = json.loads(capsys.readouterr().out)["frames"]
        assert [f["name"] for f in planned] == ["n8", "n16", "n24", "n32"]
        assert {s["status"] for f in planned for s in f["stages"]} == {"would run", "would run?"}
        with pytest.raises(GraphError, match="a dataset of 4 frames"):
            dagpipe.run(dagpipe.load_graph(graph), cache=tmp_path / "cache")

    @pytest.mark.slow
    def test_show_draws_a_frame_of_a_dataset(self, tmp_path):
        graph = toy(tmp_path)
        assert main(["show", str(graph), "--cache", str(tmp_path / "cache"), "-o", str(tmp_path / "g.png")]) == 0
        assert (tmp_path / "g.png").read_bytes()[:4] == b"\x89PNG"

    @pytest.mark.slow
    def test_failing_frame_is_reported_and_the_others_finish(self, tmp_path):
        graph = toy(tmp_path, "{stage: toy_fail, inputs: {numbers: scale}, config: {only_size: 24, message: bad frame}}")
        for executor in ("local", "processes"):
            out = tmp_path / f"out_{executor}"
            args = ["run", str(graph), "--cache", str(tmp_path / f"cache_{executor}"), "--out", str(out), "--executor", executor, "--json"]
            proc = run_cli(*args, *(["--workers", "2"] if executor != "local" else []))
            assert proc.returncode == 1, proc.stderr
            assert "Traceback" not in proc.stderr
            assert "frame 'n24'" in proc.stderr and "node 'step' (stage 'toy_fail')" in proc.stderr and "bad frame" in proc.stderr
            frames = {f["name"]: f for f in json.loads(proc.stdout)["frames"]}
            assert [frames[n]["status"] for n in ("n8", "n16", "n24", "n32")] == ["ok", "ok", "failed", "ok"]
            assert frames["n24"]["node"] == "step"
            assert sorted(frame_digests(out)) == ["n16", "n32", "n8"]
            # what the failing frame computed before the failure is kept
            rerun = run_cli(*args, *(["--workers", "2"] if executor != "local" else []))
            frames = {f["name"]: f for f in json.loads(rerun.stdout)["frames"]}
            assert frames["n24"]["status"] == "failed" and frames["n8"]["ran"] == 0

    @pytest.mark.slow
    def test_bad_dataset_is_one_clear_error(self, tmp_path):
        graph = write(
            tmp_path / "g.yaml",
            "extends: "
            + str(ROOT / "graphs" / "v1.yaml")
            + "\nnodes:\n  stereo: {stage: stereo_files, config: {dataset: frames, fx: 1000, cx: 10, cy: 10, baseline_mm: 60}}\n"
            "  segment: {stage: masks_from_file, config: {path: masks.npz}}\n",
        )
        (tmp_path / "frames").mkdir()
        (tmp_path / "frames" / "a_left.png").write_bytes(b"")
        proc = run_cli("run", str(graph), "--cache", str(tmp_path / "cache"))
        assert proc.returncode == 2 and "Traceback" not in proc.stderr
        assert "frame 'a' has a left image but no right image" in proc.stderr
        assert "node 'stereo'" in proc.stderr and "right_pattern" in proc.stderr and "a_right.png" in proc.stderr
        assert not (tmp_path / "cache" / "entries").exists() or not any((tmp_path / "cache" / "entries").iterdir())


class TestFaults:
    @pytest.mark.slow
    def test_a_stage_that_always_kills_its_worker_fails_its_frame_only(self, tmp_path):
        graph = toy(tmp_path, "{stage: toy_die_if, inputs: {numbers: scale}, config: {only_size: 24}}")
        graph.write_text(graph.read_text().replace("sizes: [8, 16, 24, 32]", "sizes: [8, 16, 24, 32, 40, 48, 56, 64]"))
        proc = run_cli("run", str(graph), "--cache", str(tmp_path / "cache"), "--json", "--executor", "processes", "--workers", "2")
        assert proc.returncode == 1 and "Traceback" not in proc.stderr
        frames = {f["name"]: f for f in json.loads(proc.stdout)["frames"]}
        assert [n for n, f in frames.items() if f["status"] == "failed"] == ["n24"]
        assert "the worker died 3 times" in frames["n24"]["error"] and frames["n24"]["ran"] == 2

    @pytest.mark.slow
    def test_a_corrupt_input_is_discarded_and_recomputed_on_the_next_run(self, tmp_path):
        graph = toy(tmp_path)
        cache = tmp_path / "cache"
        assert run_cli("run", str(graph), "--cache", str(cache), "-q").returncode == 0
        store = open_store(cache)
        made = next(e for e in store.entries() if e.provenance.get("node") == "make" and e.provenance["config"]["n"] == 16)
        chunk = max(
            (p for p in (cache / "entries" / made.key[:2] / made.key).rglob("*") if p.is_file() and "c" in p.parts),
            key=lambda p: p.stat().st_size,
        )
        data = bytearray(chunk.read_bytes())
        data[-1] ^= 0xFF
        chunk.write_bytes(bytes(data))
        args = ["run", str(graph), "--cache", str(cache), "--json", "--executor", "processes", "--workers", "2", "--set", "scale.factor=5"]
        first = run_cli(*args)
        frames = {f["name"]: f for f in json.loads(first.stdout)["frames"]}
        assert first.returncode == 1 and frames["n16"]["status"] == "failed" and "corrupt" in frames["n16"]["error"]
        assert all(frames[n]["status"] == "ok" for n in ("n8", "n24", "n32"))
        again = run_cli(*args)
        assert again.returncode == 0, again.stderr
        assert {f["name"]: f["ran"] for f in json.loads(again.stdout)["frames"]}["n16"] > 0

    def test_a_worker_with_other_code_refuses_the_task(self, tmp_path):
        from dagpipe.execution.executors import Task, run_task
        from dagpipe.model.keys import KeyParts

        graph = dagpipe.load_graph(toy(tmp_path))
        frame = expand_frames(graph)[0].graph
        node = frame.nodes["make"]
        parts = KeyParts(node.stage.name, "0" * 32, node.config_json, {}, {})
        result = run_task(open_cache(tmp_path / "cache"), Task(parts.key, node, parts, frame.name, frame.file, {}))
        assert "runs other code of stage 'toy_make'" in result.error and result.exit_code == 1
        assert not list(open_store(tmp_path / "cache").entries())


class TestCommandLine:
    @pytest.mark.parametrize(
        "args, message",
        [
            (["--executor", "local", "--workers", "2"], "--workers needs --executor processes or dask"),
            (["--executor", "processes", "--scheduler", "tcp://h:1"], "--scheduler needs --executor dask"),
            (["--executor", "dask", "--workers", "0"], "expected a whole number of at least 1"),
            (["--executor", "dask", "--workers", "2", "--scheduler", "tcp://h:1"], "not both"),
        ],
    )
    def test_misuse_is_exit_2(self, tmp_path, args, message):
        proc = run_cli("run", str(toy(tmp_path)), *args)
        assert proc.returncode == 2 and message in proc.stderr and "Traceback" not in proc.stderr

    @pytest.mark.slow
    def test_unreachable_scheduler(self, tmp_path):
        proc = run_cli(
            "run", str(toy(tmp_path)), "--cache", str(tmp_path / "cache"), "--executor", "dask", "--scheduler", "tcp://127.0.0.1:9"
        )
        assert proc.returncode == 1 and "Traceback" not in proc.stderr
        assert "cannot reach the Dask scheduler at tcp://127.0.0.1:9" in proc.stderr


class TestSchedulerAddresses:
    @pytest.mark.parametrize(
        "address, message",
        [
            ("garbage", "has no protocol"),
            ("http://127.0.0.1:8787/status", "is a web address"),
            ("tcp://[::1", "is not an address"),
            ("inproc://x", "the inproc:// protocol"),
            ("tcp://127.0.0.1", "needs a host and a port"),
        ],
    )
    @pytest.mark.slow
    def test_what_is_not_a_scheduler_address_is_exit_2(self, tmp_path, address, message):
        proc = run_cli("run", str(toy(tmp_path)), "--executor", "dask", "--scheduler", address)
        assert proc.returncode == 2 and message in proc.stderr and "Traceback" not in proc.stderr and "internal error" not in proc.stderr

    @pytest.mark.slow
    @pytest.mark.parametrize("address", ["tcp://user:PASS@127.0.0.1:1", "tcp://bob:PASS@host:99999", "tls://PASS@[::1"])
    def test_a_password_in_the_address_is_refused_and_never_echoed(self, tmp_path, address):
        proc = run_cli("run", str(toy(tmp_path)), "--executor", "dask", "--scheduler", address, "--json")
        assert proc.returncode == 2 and "no user or password" in proc.stderr
        assert "PASS" not in proc.stderr + proc.stdout

    @staticmethod
    def _server(greeting: bytes | None):
        """A loopback TCP server that greets with ``greeting`` (None: waits for a request, as a web server does)."""
        import socket
        import threading

        listener = socket.socket()
        listener.bind(("127.0.0.1", 0))
        listener.listen()
        stop = threading.Event()

        def serve() -> None:
            listener.settimeout(0.2)
            while not stop.is_set():
                try:
                    conn, _ = listener.accept()
                except OSError:
                    continue
                if greeting is not None:
                    conn.sendall(greeting)
                stop.wait(10)
                conn.close()

        threading.Thread(target=serve, daemon=True).start()
        return listener, stop

    @pytest.mark.slow
    @pytest.mark.parametrize("greeting, message", [(None, "sent nothing in 5 s"), (b"SSH-2.0-OpenSSH_9.2\r\n", "greets with 'SSH-2.0-'")])
    def test_something_else_on_the_port_is_said_in_seconds(self, tmp_path, greeting, message):
        listener, stop = self._server(greeting)
        try:
            start = time.monotonic()
            proc = run_cli(
                "run",
                str(toy(tmp_path)),
                "--cache",
                str(tmp_path / "cache"),
                "--executor",
                "dask",
                "--scheduler",
                f"tcp://127.0.0.1:{listener.getsockname()[1]}",
            )
            assert time.monotonic() - start < 60
        finally:
            stop.set()
            listener.close()
        assert proc.returncode == 1 and message in proc.stderr and "Traceback" not in proc.stderr

    @pytest.mark.slow
    def test_a_real_scheduler_passes_the_probe(self, tmp_path):
        from distributed import LocalCluster

        with LocalCluster(
            n_workers=1, processes=False, threads_per_worker=1, protocol="tcp", host="127.0.0.1", dashboard_address=None
        ) as cluster:
            proc = run_cli(
                "run",
                str(toy(tmp_path)),
                "--cache",
                str(tmp_path / "cache"),
                "--executor",
                "dask",
                "--scheduler",
                cluster.scheduler_address,
                "--json",
                "-q",
            )
        assert proc.returncode == 0, proc.stderr[-2000:]
        assert all(f["status"] == "ok" for f in json.loads(proc.stdout)["frames"])


class TestDask:
    @pytest.mark.slow
    def test_flight_on_two_workers_equals_local(self, tmp_path):
        graph = str(ROOT / "graphs" / "flight_demo.yaml")
        four = [*SMALL, "--set", "stereo.frames=4"]
        local = run_cli("run", graph, *four, "--cache", str(tmp_path / "c_local"), "--out", str(tmp_path / "local"), "--json")
        assert local.returncode == 0, local.stderr
        dask = run_cli(
            "run",
            graph,
            *four,
            "--cache",
            str(tmp_path / "c_dask"),
            "--out",
            str(tmp_path / "dask"),
            "--json",
            "--executor",
            "dask",
            "--workers",
            "2",
        )
        assert dask.returncode == 0, dask.stderr
        assert "Dask dashboard: http" in dask.stderr
        a, b = json.loads(local.stdout), json.loads(dask.stdout)
        assert [f["name"] for f in b["frames"]] == ["seed0", "seed1", "seed2", "seed3"]
        assert [f["metrics"] for f in a["frames"]] == [f["metrics"] for f in b["frames"]]
        assert a["aggregate"] == b["aggregate"] and b["aggregate"]["avg_sigma_z_mm"]["frames"] == 4
        assert frame_digests(tmp_path / "local") == frame_digests(tmp_path / "dask")
        assert len(frame_digests(tmp_path / "dask")) == 4
        # a re-run is fully cached and starts no cluster
        again = run_cli(
            "run",
            graph,
            *four,
            "--cache",
            str(tmp_path / "c_dask"),
            "--out",
            str(tmp_path / "dask"),
            "--json",
            "--executor",
            "dask",
            "--workers",
            "2",
        )
        assert again.returncode == 0, again.stderr
        assert all(f["ran"] == 0 for f in json.loads(again.stdout)["frames"]) and "dashboard" not in again.stderr
        # the report reads the frames as runs
        assert main(["report", str(tmp_path / "dask")]) == 0

    @pytest.mark.slow
    @pytest.mark.parametrize("executor", ["dask", "processes"])
    def test_worker_killed_mid_task_is_retried(self, tmp_path, executor):
        marker = tmp_path / "attempted"
        graph = toy(tmp_path, f"{{stage: toy_die_once, inputs: {{numbers: scale}}, config: {{marker: '{marker}'}}}}")
        proc = run_cli(
            "run",
            str(graph),
            "--cache",
            str(tmp_path / "cache"),
            "--out",
            str(tmp_path / "out"),
            "--json",
            "--executor",
            executor,
            "--workers",
            "2",
        )
        assert proc.returncode == 0, proc.stderr
        assert marker.exists(), "the first attempt must have killed its worker"
        # what the libraries say of the dead worker (leaked semaphores, lost keys) is not for the user
        assert "resource_tracker" not in proc.stderr and "distributed." not in proc.stderr, proc.stderr
        frames = json.loads(proc.stdout)["frames"]
        assert [f["status"] for f in frames] == ["ok"] * 4
        assert [f["metrics"]["count"] for f in frames] == [8, 16, 24, 32]
        store = open_store(tmp_path / "cache")
        assert all(store.verify(e.key) is None for e in store.entries())
        # the same results as a clean local run
        local = run_frames(expand_frames(dagpipe.load_graph(graph)), tmp_path / "clean", out_dir=tmp_path / "local")
        assert all(f.ok for f in local.frames)
        assert frame_digests(tmp_path / "out") == frame_digests(tmp_path / "local")


# A Dask preload runs in each worker before it serves: this one kills the worker (while the cluster
# starts), always or only the first time when given a marker file.
DYING_PRELOAD = """
import os
marker = os.environ.get("DAGPIPE_TEST_MARKER")
if not marker or not os.path.exists(marker):
    if marker:
        open(marker, "w").close()
    os._exit(3)
"""


class TestDaskClusterStart:
    def preload_env(self, tmp_path: Path, marker: Path | None) -> dict[str, str]:
        (tmp_path / "dying_preload.py").write_text(DYING_PRELOAD)
        env = {
            "PYTHONPATH": os.pathsep.join([str(tmp_path), str(ROOT)]),
            "DASK_DISTRIBUTED__WORKER__PRELOAD": '["dying_preload"]',
        }
        if marker is not None:
            env["DAGPIPE_TEST_MARKER"] = str(marker)
        return env

    @pytest.mark.slow
    def test_a_worker_killed_while_the_cluster_starts_is_retried(self, tmp_path):
        marker = tmp_path / "died"
        proc = run_cli(
            "run",
            str(toy(tmp_path)),
            "--cache",
            str(tmp_path / "cache"),
            "--json",
            "-q",
            "--executor",
            "dask",
            "--workers",
            "1",
            env=self.preload_env(tmp_path, marker),
        )
        assert marker.exists(), "the first start must have lost its worker"
        assert proc.returncode == 0, proc.stderr
        assert "failed to start (attempt 1 of 3)" in proc.stderr
        assert [f["status"] for f in json.loads(proc.stdout)["frames"]] == ["ok"] * 4

    @pytest.mark.slow
    def test_a_cluster_that_never_starts_is_a_clear_error(self, tmp_path):
        proc = run_cli(
            "run",
            str(toy(tmp_path)),
            "--cache",
            str(tmp_path / "cache"),
            "--json",
            "-q",
            "--executor",
            "dask",
            "--workers",
            "1",
            env=self.preload_env(tmp_path, None),
        )
        assert proc.returncode == 1, proc.stderr
        assert "internal error" not in proc.stderr and "Traceback" not in proc.stderr
        assert "cannot start a local Dask cluster of 1 worker (3 attempts)" in proc.stderr
        assert json.loads(proc.stdout)["error"]["kind"] == "error"

    @pytest.mark.slow
    def test_nothing_a_run_opens_listens_beyond_loopback(self, tmp_path):
        import ipaddress

        import psutil

        listening: list[tuple[int, str]] = []

        class Started(Hook):
            def executor_started(self, dashboard: str | None) -> None:
                me = psutil.Process()
                for process in [me, *me.children(recursive=True)]:
                    for connection in process.net_connections(kind="inet"):
                        if connection.status == psutil.CONN_LISTEN:
                            listening.append((process.pid, connection.laddr.ip))

        graph = dagpipe.load_graph(toy(tmp_path))
        result = run_frames(expand_frames(graph), tmp_path / "cache", executor="dask", workers=2, hooks=Started())
        assert all(f.ok for f in result.frames)
        assert result.dashboard and result.dashboard.startswith("http://127.0.0.1:")
        assert len({pid for pid, _ in listening}) >= 3, listening  # the scheduler here, and two workers and their nannies
        assert all(ipaddress.ip_address(ip).is_loopback for _, ip in listening), listening


class TestTLS:
    @pytest.mark.slow
    def test_a_tls_cluster_with_generated_certificates(self, tmp_path):
        pytest.importorskip("cryptography")
        from distributed import LocalCluster, Security

        security = Security.temporary()  # a certificate authority and certificates made here, with cryptography
        files = {}
        for name, text in (("ca", security.tls_ca_file), ("cert", security.tls_client_cert), ("key", security.tls_client_key)):
            files[name] = tmp_path / f"{name}.pem"
            files[name].write_text(text)
        graph = toy(tmp_path)
        with LocalCluster(
            n_workers=1, processes=False, threads_per_worker=1, protocol="tls", security=security, host="127.0.0.1", dashboard_address=None
        ) as cluster:
            address = cluster.scheduler_address
            assert address.startswith("tls://")
            tls = ["--tls-ca-file", str(files["ca"]), "--tls-cert", str(files["cert"]), "--tls-key", str(files["key"])]
            proc = run_cli(
                "run",
                str(graph),
                "--cache",
                str(tmp_path / "cache"),
                "--executor",
                "dask",
                "--scheduler",
                address,
                *tls,
                "--out",
                str(tmp_path / "out"),
                "--json",
                "-q",
            )
            assert proc.returncode == 0, proc.stderr[-2000:]
            assert all(f["status"] == "ok" for f in json.loads(proc.stdout)["frames"])
            # without the certificates: one clear error, nothing run
            bare = run_cli("run", str(graph), "--cache", str(tmp_path / "c2"), "--executor", "dask", "--scheduler", address, "-q")
            assert bare.returncode != 0 and "give --tls-ca-file" in bare.stderr and "Traceback" not in bare.stderr
            # a plain tcp:// client cannot talk to it
            plain = run_cli(
                "run",
                str(graph),
                "--cache",
                str(tmp_path / "c3"),
                "--executor",
                "dask",
                "--scheduler",
                address.replace("tls://", "tcp://"),
                "-q",
            )
            assert plain.returncode != 0 and "Traceback" not in plain.stderr
        incomplete = run_cli("run", str(graph), "--executor", "dask", "--scheduler", "tls://127.0.0.1:9", "--tls-cert", str(files["cert"]))
        assert incomplete.returncode == 2 and "all three" in incomplete.stderr
