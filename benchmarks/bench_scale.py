"""Pixel parameters true to scale: V2's recall and V6's thin branches kept whole at half size against full size.

``dagpipe ablate benchmarks/specs/scale.yaml`` in a fresh process on a fresh
cache (V2 and V6 over 10 seeds of the paper's scene and of the dense one, at
full size, at half size with the pixel fields converted from the paper's
1920-px frames, and at half size with the paper's numbers as the half-size
frame's own pixels), then, from the runs' ``metrics.json``, side by side
for each way of giving the half-size parameters: the mean over all branches
of V2's recall and over the thin ones of V6's ``branch_connected``, their
relative difference from full size, and its 95 % interval from resampling
seeds (a seed's scenes at both sizes together: the same layouts). The goal
is within 10 % (relative).

Run: .venv/bin/python benchmarks/bench_scale.py [--seeds N]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
from _ablate import ROOT, ablate_fresh, load_runs

SPEC = ROOT / "benchmarks" / "specs" / "scale.yaml"
GOALS = (("v2", "recall", None), ("v6", "branch_connected", "thin"))


def _values(metrics: dict, metric: str, flag: str | None) -> list[float]:
    return [float(b[metric]) for b in metrics["branches"] if b.get(metric) is not None and (flag is None or b.get(flag))]


def _relative(
    full: list[list[float]], half: list[list[float]], rng: np.random.Generator, resamples: int = 4000
) -> tuple[float, float, float]:
    """half / full - 1 of the pooled means, and its interval from resampling seeds (both sizes of a seed together)."""

    def ratio(picks: np.ndarray) -> float:
        a = np.concatenate([full[i] for i in picks]) if len(picks) else np.zeros(0)
        b = np.concatenate([half[i] for i in picks])
        return float(b.mean() / a.mean() - 1) if a.size and a.mean() else float("nan")

    seeds = np.arange(len(full))
    estimate = ratio(seeds)
    draws = [ratio(rng.integers(0, len(full), len(full))) for _ in range(resamples)]
    low, high = np.nanpercentile(draws, [2.5, 97.5])
    return estimate, float(low), float(high)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-scale-") as tmp:
        out, seconds = ablate_fresh(SPEC, Path(tmp), args.seeds)
        print(f"dagpipe ablate scale.yaml ({args.seeds} seeds x 6 conditions x V2, V6): {seconds:.0f} s")
        runs = load_runs(out)
        rng = np.random.default_rng(0)
        print("| version | metric | full size | half, converted (default) | vs full | half, raw pixels | vs full |")
        print("|---|---|---:|---:|---:|---:|---:|")
        for variant, metric, flag in GOALS:
            cells = []
            per_seed = {}
            for size in ("full", "half", "half_raw_pixels"):
                per_seed[size] = [
                    _values(runs[f"{size}-s{s}"][variant], metric, flag) + _values(runs[f"{size}_dense-s{s}"][variant], metric, flag)
                    for s in range(args.seeds)
                ]
            full = np.concatenate(per_seed["full"])
            cells.append(f"{full.mean():.3f} ({full.size})")
            for size in ("half", "half_raw_pixels"):
                values = np.concatenate(per_seed[size])
                rel, low, high = _relative(per_seed["full"], per_seed[size], rng)
                cells += [f"{values.mean():.3f}", f"{100 * rel:+.1f} % [{100 * low:+.1f}, {100 * high:+.1f}]"]
            label = f"{metric}@{flag}" if flag else metric
            print(f"| {variant} | {label} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
