"""The pruning geometry against the truth, over independent scenes, as a user runs it.

``dagpipe ablate benchmarks/specs/geometry.yaml`` in a fresh process on a
fresh cache (V6, V1 and V2 at full size on 5 seeds of the paper's scene and
of the dense one, and V6 measuring as the project did before: the mask's
own edges, the fit on the smoothed depth), then, from the runs'
``metrics.json``, per version:

- the diameter's |relative error| (median and 95th percentile) of the
  reported diameter, the silhouette width estimate and the cylinder fit,
  for branches at least 20 px wide in the image and for thinner ones
  (goals: median <= 5 % and <= 10 %; the fit never worse than the width);
- how many branches the width estimate flagged as occluded (a nearer
  surface or the frame bounds most of the silhouette), and their error;
- the surface distance's |error| against the truth over the same pixels,
  as a share of the distance (goal: median <= 0.5 %);
- the fitted axis's distance from the true axis at the cut point
  (median, 90th and 95th percentiles, mm);
- V6 with its cylinder fit unbounded (``fit_chord_bound: null``): what the
  raw depth's cross-sections alone say of a diameter.

Run: .venv/bin/python benchmarks/bench_geometry.py [--seeds N]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
from _ablate import ROOT, ablate_fresh, load_runs

SPEC = ROOT / "benchmarks" / "specs" / "geometry.yaml"
WIDE_PX = 20.0
VERSIONS = {"base": "v6", "v1": "v1", "v2": "v2", "before": "v6 as before", "free": "v6, fit unbounded"}


def _branches(runs: dict[str, dict[str, dict]], variant: str) -> list[dict]:
    return [b for versions in runs.values() for b in versions[variant]["branches"] if b.get("gt_diameter_mm")]


def _percentiles(values: list[float], points: tuple[float, ...] = (50, 95)) -> str:
    if not values:
        return "—"
    return " / ".join(f"{v:.1f}" for v in np.percentile(values, points))


def _relative(records: list[dict], field: str) -> list[float]:
    return [100 * abs(b[field] - b["gt_diameter_mm"]) / b["gt_diameter_mm"] for b in records if b.get(field) is not None]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-geometry-") as tmp:
        out, seconds = ablate_fresh(SPEC, Path(tmp), args.seeds)
        print(
            f"dagpipe ablate geometry.yaml ({args.seeds} seeds x 2 conditions x V6, V1, V2, V6 as before, V6 fit unbounded; full size): {seconds:.0f} s"
        )
        print()
        print("Diameter |relative error| in %, median / 95th percentile (branches):")
        print(
            "| version | reported, >= 20 px | reported, < 20 px | silhouette width, >= 20 px | < 20 px | cylinder fit, >= 20 px | < 20 px | flagged occluded (their median) |"
        )
        print("|---|---:|---:|---:|---:|---:|---:|---:|")
        rows = {}
        runs = load_runs(out)
        for variant, label in VERSIONS.items():
            records = rows[label] = _branches(runs, variant)
            wide = [b for b in records if (b.get("gt_width_px") or 0) >= WIDE_PX]
            thin = [b for b in records if (b.get("gt_width_px") or 0) < WIDE_PX]
            flagged = [b for b in records if b.get("width_occluded")]
            cells = []
            for field in ("diameter_mm", "diameter_width_mm", "diameter_fit_mm"):
                for group in (wide, thin):
                    values = _relative(group, field)
                    cells.append(f"{_percentiles(values)} ({len(values)})")
            flagged_error = _relative(flagged, "diameter_mm")
            cells.append(f"{len(flagged)} ({np.median(flagged_error):.1f})" if flagged_error else f"{len(flagged)}")
            print(f"| {label} | " + " | ".join(cells) + " |")
        print()
        print("Distance and cut point (branches with measured geometry):")
        print("| version | distance error / distance, % (median / p95) | axis at the cut point, mm (median / p90 / p95) |")
        print("|---|---:|---:|")
        for variant, records in rows.items():
            distance = [100 * b["gt_support_distance_rel_error"] for b in records if b.get("gt_support_distance_rel_error") is not None]
            cut = [b["gt_cut_point_error_mm"] for b in records if b.get("gt_cut_point_error_mm") is not None]
            print(f"| {variant} | {_percentiles(distance)} ({len(distance)}) | {_percentiles(cut, (50, 90, 95))} ({len(cut)}) |")


if __name__ == "__main__":
    main()
