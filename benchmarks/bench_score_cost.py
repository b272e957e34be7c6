"""What the score without truth costs a frame, as a user runs it.

``dagpipe run graphs/v6.yaml`` (the default scene, 1920x1080, figures apart)
in a fresh process on a fresh cache, ``--runs`` times. Each stage's seconds
come from the run's own ``--json`` (its key, lookup, compute and store):
``photometric_depth`` (once per frame for every version) and
``branch_quality``, each against the same run's SGBM, and the whole
process's wall time.

Run: .venv/bin/python benchmarks/bench_score_cost.py [--runs 5] [--scale 1.0]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
from pathlib import Path

from bench_pipeline import dagpipe_run

STAGES = ("photometric_depth", "branch_quality")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--scale", type=float, default=1.0)
    args = parser.parse_args()
    seconds: dict[str, list[float]] = {name: [] for name in ("disparity", *STAGES)}
    walls = []
    for _ in range(args.runs):
        with tempfile.TemporaryDirectory(prefix="bench-score-") as tmp:
            summary, wall = dagpipe_run(
                "graphs/v6.yaml",
                "--set",
                f"stereo.scale={args.scale}",
                "--skip",
                "figures",
                cache=Path(tmp) / "cache",
                out=Path(tmp) / "out",
            )
        stages = {s["id"]: s for s in summary["stages"]}
        for name in seconds:
            seconds[name].append(stages[name]["seconds"])
        walls.append(wall)
    sgbm = seconds["disparity"]
    print(f"dagpipe run graphs/v6.yaml, scale {args.scale}, {args.runs} fresh processes on fresh caches (figures apart)")
    print(f"SGBM (the disparity node): median {statistics.median(sgbm):.2f} s ({min(sgbm):.2f}-{max(sgbm):.2f})")
    print("| per frame, fresh process | median s | x the same run's SGBM, median (range) |")
    print("|---|---:|---:|")
    for name in STAGES:
        ratios = [s / d for s, d in zip(seconds[name], sgbm)]
        print(
            f"| `{name}` | {statistics.median(seconds[name]):.2f} | "
            f"{statistics.median(ratios):.2f} x ({min(ratios):.2f}-{max(ratios):.2f}) |"
        )
    print(f"| the whole `dagpipe run` (wall) | {statistics.median(walls):.1f} ({min(walls):.1f}-{max(walls):.1f}) | |")


if __name__ == "__main__":
    main()
