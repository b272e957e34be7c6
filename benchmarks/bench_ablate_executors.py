"""An ablation's variants side by side on workers against one after another, as a user runs it.

``dagpipe ablate benchmarks/specs/table2.yaml`` (the paper's Table II: V1-V6
over 90 scenes, 540 runs) in a fresh process on a fresh cache, first with the
local executor (one variant after another), then with ``--executor processes
--workers N`` (the variants are frames of one scheduler run, a computation
they share runs once), optionally on a Dask LocalCluster too. Prints the
wall times, their ratio, and whether the statistics came out identical.

Run: .venv/bin/python benchmarks/bench_ablate_executors.py [--seeds 10] [--workers 2] [--dask]
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from _ablate import ROOT, ablate_fresh

SPEC = ROOT / "benchmarks" / "specs" / "table2.yaml"


def statistics_of(out: Path) -> dict:
    return json.loads((out / "statistics.json").read_text())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--dask", action="store_true", help="also on a Dask LocalCluster of --workers processes")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-ablate-executors-") as tmp:
        work = Path(tmp)
        out, serial = ablate_fresh(SPEC, work, args.seeds, label="-local")
        reference = statistics_of(out)
        print(f"table2.yaml, {args.seeds} seeds, fresh process and cache each")
        print(f"local (one variant after another): {serial:7.1f} s")
        executors = [("processes", ["--executor", "processes", "--workers", str(args.workers)])]
        if args.dask:
            executors.append(("dask", ["--executor", "dask", "--workers", str(args.workers)]))
        for label, options in executors:
            out, seconds = ablate_fresh(SPEC, work, args.seeds, *options, label=f"-{label}")
            statistics = statistics_of(out)
            same = "identical statistics" if statistics == reference else "STATISTICS DIFFER"
            print(f"{label}, {args.workers} workers:            {seconds:7.1f} s  ({serial / seconds:.2f}x faster; {same})")


if __name__ == "__main__":
    main()
