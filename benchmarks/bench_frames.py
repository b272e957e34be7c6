"""Frames per second of a dataset: the local executor against Dask with 1 and 2 workers (issue: datasets + Dask).

Each executor runs ``graphs/flight_demo.yaml`` (V6 over synthetic frames) from
its own empty cache, as a user would (``dagpipe run ... --executor``), in
the same benchmark run; the Dask runs include starting their LocalCluster.

Run: .venv/bin/python benchmarks/bench_frames.py [--frames 4] [--scale 0.5]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=4)
    parser.add_argument("--scale", type=float, default=0.5, help="scene scale (1.0: 1920x1080)")
    args = parser.parse_args()
    sets = ["--set", f"stereo.frames={args.frames}", "--set", f"stereo.scale={args.scale}"]
    runs = [
        ("local", []),
        ("dask, 1 worker", ["--executor", "dask", "--workers", "1"]),
        ("dask, 2 workers", ["--executor", "dask", "--workers", "2"]),
    ]
    with tempfile.TemporaryDirectory(prefix="bench-frames-") as tmp:
        figures = {}
        for index, (name, extra) in enumerate(runs):
            start = time.perf_counter()
            proc = subprocess.run(
                [
                    sys.executable,
                    "-m",
                    "dagpipe",
                    "run",
                    "graphs/flight_demo.yaml",
                    *sets,
                    *extra,
                    "--json",
                    "-q",
                    "--cache",
                    f"{tmp}/cache{index}",
                    "--out",
                    f"{tmp}/out{index}",
                ],
                capture_output=True,
                text=True,
                cwd=ROOT,
                check=True,
            )
            seconds = time.perf_counter() - start
            frames = json.loads(proc.stdout)["frames"]
            assert all(f["status"] == "ok" for f in frames), frames
            figures[name] = seconds
            print(f"{name:<16} {seconds:7.1f} s  {args.frames / seconds:.3f} frames/s", flush=True)
    base = figures["local"]
    print(
        f"{args.frames} frames at scale {args.scale}; speed-up over local: "
        + ", ".join(f"{n} {base / s:.2f}x" for n, s in figures.items() if n != "local")
    )


if __name__ == "__main__":
    main()
