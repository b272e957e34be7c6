"""Long reliability run: seeded SIGKILL points and concurrent processes on one cache.

Prints how many trials ran and how many survived (the next run completed,
the cache verified, and the outputs were bit-identical to a clean run's).
The short version of each check runs in CI (tests/test_reliability.py).

Run: .venv/bin/python benchmarks/bench_reliability.py [--kills 50] [--procs 4] [--trials 10]
"""

from __future__ import annotations

import argparse
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ["DAGPIPE_PLUGINS"] = "tests.toy_stages"

from tests.test_reliability import TOY, outputs  # noqa: E402

ENV = {**os.environ, "PYTHONPATH": str(ROOT)}


def cli(*args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "dagpipe", *args], cwd=ROOT, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True
    )


def verified(cache: Path) -> bool:
    return (
        subprocess.run(
            [sys.executable, "-m", "dagpipe", "cache", "verify", "--cache", str(cache)], cwd=ROOT, env=ENV, capture_output=True
        ).returncode
        == 0
    )


def kills(n: int, graph: Path, clean: dict, work: Path) -> int:
    rng = random.Random(1234)
    survived = 0
    for trial in range(n):
        cache = work / f"kill{trial}"
        proc = cli("run", str(graph), "--cache", str(cache), "-q")
        time.sleep(rng.uniform(0.05, 1.6))
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        resumed = cli("run", str(graph), "--cache", str(cache), "-q")
        resumed.communicate()
        ok = resumed.returncode == 0 and verified(cache) and outputs(graph, cache) == clean
        survived += ok
        shutil.rmtree(cache, ignore_errors=True)
    return survived


def concurrent(procs: int, trials: int, graph: Path, clean: dict, work: Path) -> int:
    survived = 0
    for trial in range(trials):
        cache = work / f"conc{trial}"
        running = [cli("run", str(graph), "--cache", str(cache), "-q") for _ in range(procs)]
        codes = [p.wait() for p in running]
        ok = all(c == 0 for c in codes) and verified(cache) and outputs(graph, cache) == clean
        survived += ok
        shutil.rmtree(cache, ignore_errors=True)
    return survived


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--kills", type=int, default=50)
    parser.add_argument("--procs", type=int, default=4)
    parser.add_argument("--trials", type=int, default=10)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        graph = work / "toy.yaml"
        graph.write_text(TOY)
        clean = outputs(graph, work / "clean")
        start = time.perf_counter()
        k = kills(args.kills, graph, clean, work)
        print(f"SIGKILL at seeded random moments: {args.kills} trials, {k} survived ({time.perf_counter() - start:.0f} s)")
        start = time.perf_counter()
        c = concurrent(args.procs, args.trials, graph, clean, work)
        print(f"{args.procs} concurrent processes on one cache: {args.trials} trials, {c} survived ({time.perf_counter() - start:.0f} s)")


if __name__ == "__main__":
    main()
