"""Cache overhead and fully cached re-runs (issue: dagpipe core).

Prints:
- per-stage cache overhead (key + hash + store + lookup) for a 1920x1080
  float32 output, in ms and as a fraction of the stage's own time;
- wall time of a fully cached re-run of a 15-stage toy graph;
- ``python -c "import dagpipe"``, and a fully cached ``dagpipe run
  graphs/v6.yaml`` against ``python -c "import numpy, cv2, zarr, pydantic"``.

Run: .venv/bin/python benchmarks/bench_cache.py
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ["DAGPIPE_PLUGINS"] = "tests.toy_stages"


def best(fn, repeat=5):
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times), statistics.median(times)


def wall(cmd: list[str], repeat: int = 5, env: dict | None = None) -> float:
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        subprocess.run(cmd, cwd=ROOT, check=True, capture_output=True, env=env)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def overhead() -> None:
    from dagpipe.cache.local import LocalZarrStore
    from dagpipe.model.hashing import digest_value
    from tests.toy_stages import BigConfig, toy_big

    with tempfile.TemporaryDirectory() as tmp:
        store = LocalZarrStore(tmp)
        own, _ = best(lambda: toy_big(BigConfig()))
        value = toy_big(BigConfig())
        hash_s, _ = best(lambda: digest_value(value))
        counter = iter(range(10**6))

        def put():
            key = f"{next(counter):032x}"
            store.save(key, {"image": value}, {})
            return key

        put_s, _ = best(put)
        key = put()
        lookup_s, _ = best(lambda: store.lookup(key))
        info = store.lookup(key)
        load_s, _ = best(lambda: store.load(info, "image"))
    total = hash_s + put_s + lookup_s
    print("cache overhead for one 1920x1080 float32 output (best of 5):")
    print(f"  digest (xxh3-128)        {hash_s * 1e3:7.2f} ms")
    print(f"  store (zarr v3, atomic)  {put_s * 1e3:7.2f} ms   (includes hashing for the record)")
    print(f"  lookup (metadata check)  {lookup_s * 1e3:7.2f} ms")
    print(f"  load + verify            {load_s * 1e3:7.2f} ms   (only when a consumer re-runs)")
    print(f"  total on a miss          {total * 1e3:7.2f} ms = {total / own:.2f} x the stage's own {own * 1e3:.1f} ms")


GRAPH = """name: bench15
nodes:
  n0: {stage: toy_big}
""" + "".join(f"  n{i}: {{stage: toy_scale, inputs: {{numbers: n{i - 1}}}, config: {{factor: 1.0001}}}}\n" for i in range(1, 15))


def cached_rerun() -> None:
    import dagpipe

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "g.yaml"
        path.write_text(GRAPH)
        graph = dagpipe.load_graph(path)
        start = time.perf_counter()
        dagpipe.run(graph, cache=Path(tmp) / "c")
        cold = time.perf_counter() - start
        warm, _ = best(lambda: dagpipe.run(graph, cache=Path(tmp) / "c"))
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        cli = wall(
            [sys.executable, "-m", "dagpipe", "run", str(path), "--cache", str(Path(tmp) / "c"), "-q", "--out", str(Path(tmp) / "o")],
            env=env,
        )
    print(
        f"15-stage graph of 1920x1080 float32 outputs: cold run {cold:.2f} s, fully cached re-run {warm * 1e3:.1f} ms in-process, {cli:.2f} s as a CLI process"
    )


def startup() -> None:
    imp = wall([sys.executable, "-c", "import dagpipe"])
    base = wall([sys.executable, "-c", "import numpy, cv2, zarr, pydantic"])
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [str(ROOT / ".venv/bin/dagpipe"), "run", "graphs/v6.yaml", "--cache", tmp, "--out", str(Path(tmp) / "out"), "-q"]
        env = {k: v for k, v in os.environ.items() if k != "DAGPIPE_PLUGINS"}
        subprocess.run(cmd, cwd=ROOT, check=True, capture_output=True, env=env)
        v6 = wall(cmd, env=env)
    print(f'python -c "import dagpipe":                        {imp * 1e3:6.0f} ms')
    print(f'python -c "import numpy, cv2, zarr, pydantic":     {base * 1e3:6.0f} ms')
    print(f"fully cached dagpipe run graphs/v6.yaml:           {v6 * 1e3:6.0f} ms = {v6 / base:.2f} x that import (goal <= 2)")


if __name__ == "__main__":
    overhead()
    cached_rerun()
    startup()
