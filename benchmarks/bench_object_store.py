"""The cache on object storage against the local directory, on a loopback S3 endpoint (moto's server).

Loopback measures the protocol (requests, encoding, the commit), not a
network. Side by side in one run:

1. Per entry: store, look up and load one 1920x1080 float32 frame and one
   per-branch output (nine 300x800 float32 crops and their masks), local
   directory against ``s3://``; the ratios.
2. The client's floor: obstore's own PUT and GET of 8 MB and of 4 KB,
   what one request of an entry costs at least.
3. A fully cached ``dagpipe run graphs/v6.yaml`` (scale 0.5) in a fresh
   process from the S3 cache against the local one.

Run: .venv/bin/python benchmarks/bench_object_store.py
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def best(fn, repeat=5) -> float:
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def main() -> None:
    from moto.server import ThreadedMotoServer

    logging.getLogger("werkzeug").setLevel(logging.ERROR)
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=0)
    server.start()
    host, port = server.get_host_and_port()
    env = {
        "AWS_ACCESS_KEY_ID": "bench",
        "AWS_SECRET_ACCESS_KEY": "bench",
        "AWS_DEFAULT_REGION": "us-east-1",
        "AWS_ENDPOINT_URL": f"http://{host}:{port}",
    }
    os.environ.update(env)
    import boto3  # moto's dependency: the bucket is made by its owner

    boto3.client("s3").create_bucket(Bucket="bench")
    from dagpipe.cache.local import LocalZarrStore
    from dagpipe.cache.objects import ObjectStore
    from dagpipe.cache.testing import ConformanceValue, key

    rng = np.random.default_rng(0)
    frame = {"depth": ConformanceValue((1000 + 50 * rng.standard_normal((1080, 1920))).astype(np.float32))}
    crops = tuple((1000 + 50 * rng.standard_normal((300, 800))).astype(np.float32) for _ in range(9))
    masks = tuple(rng.random((300, 800)) > 0.3 for _ in range(9))
    branches = {"branches": ConformanceValue(np.zeros(9, np.float32), crops + masks)}
    with tempfile.TemporaryDirectory(prefix="bench-objects-") as tmp:
        stores = {"local": LocalZarrStore(Path(tmp) / "local"), "s3": ObjectStore("s3://bench/entries")}
        print(f"1. per entry (best of 5, ms)\n{'output':<22}{'store':<7}{'save':>8}{'lookup':>9}{'load':>8}")
        figures: dict[tuple[str, str], tuple[float, float, float]] = {}
        for label, outputs in (("1080p frame", frame), ("per-branch crops", branches)):
            for name, store in stores.items():
                counter = iter(range(10**6))
                save = best(
                    lambda store=store, label=label, counter=counter, outputs=outputs: store.save(
                        key(f"{label}{next(counter)}"), outputs, {}
                    )
                )
                k = key(f"{label}0")
                lookup = best(lambda store=store, k=k: store.lookup(k))
                info = store.lookup(k)
                load = best(lambda store=store, info=info, outputs=outputs: [store.load(info, port) for port in outputs])
                figures[(label, name)] = (save, lookup, load)
                print(f"{label:<22}{name:<7}{save * 1e3:8.1f}{lookup * 1e3:9.2f}{load * 1e3:8.1f}")
            (s0, l0, d0), (s1, l1, d1) = figures[(label, "local")], figures[(label, "s3")]
            print(f"{'':<22}{'s3/local':<7}{s1 / s0:8.2f}{l1 / l0:9.1f}{d1 / d0:8.2f}")

        print("\n2. the client's own requests (best of 5, ms)")
        import obstore

        ob = stores["s3"].store
        for size in (8 << 20, 4 << 10):
            data = os.urandom(size)
            put = best(lambda size=size, data=data: obstore.put(ob, f"raw/{size}", data))
            get = best(lambda size=size: bytes(obstore.get(ob, f"raw/{size}").bytes()))
            print(f"{size:>9} B  PUT {put * 1e3:7.1f}  GET {get * 1e3:7.1f}")

        print("\n3. a fully cached dagpipe run graphs/v6.yaml (scale 0.5), fresh process")
        walls = {}
        for name, cache in (("local", str(Path(tmp) / "cache")), ("s3", "s3://bench/v6")):
            command = [
                sys.executable,
                "-m",
                "dagpipe",
                "run",
                "graphs/v6.yaml",
                "--set",
                "stereo.scale=0.5",
                "--cache",
                cache,
                "-q",
                "--out",
                str(Path(tmp) / f"out-{name}"),
            ]
            run_env = {**os.environ, "DAGPIPE_STATE": str(Path(tmp) / f"state-{name}")}
            subprocess.run(command, check=True, cwd=ROOT, env=run_env, capture_output=True)  # fills the cache
            start = time.perf_counter()
            subprocess.run(command, check=True, cwd=ROOT, env=run_env, capture_output=True)
            walls[name] = time.perf_counter() - start
            print(f"{name:<6} {walls[name]:.2f} s")
        print(f"s3/local {walls['s3'] / walls['local']:.2f}")
    server.stop()


if __name__ == "__main__":
    main()
