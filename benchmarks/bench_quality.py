"""Does the score without truth agree with the truth? ``branch_quality`` against the true depth error, σ_Z beside.

``dagpipe ablate benchmarks/specs/quality.yaml`` in a fresh process on a fresh
cache (V1-V6 on 20 held-out seeds of the paper's scene and of the dense one,
half size), then, from the runs' ``metrics.json``:

Against two truths: ``gt_mask_mae_mm``, the true error over the same pixels
(every kept pixel), and ``gt_branch_mae_mm``, over the true branch's pixels
only (the issue's goals):

1. Across branches and versions, the rank correlation (Spearman) of each
   branch's score with its true error: pooled over every scene's branches,
   and the median of the scenes' own, each with its 95 % interval from
   resampling seeds (a seed's two scenes together). The goal is at least 0.7.
2. Per scene, whether the version with the lowest frame score
   (``avg_est_mask_mae_mm``) is the version with the lowest true error (the
   frame's average of the same truth); and how much worse the picked
   version's true error is than the best's (the regret). The goal is the
   best in at least 80 % of scenes.
3. The same for σ_Z (``sigma_z_mm``, ``avg_sigma_z_mm``), the paper's
   measure, and for support (the kept share of the segmenter's mask; higher
   taken as better), so the score is seen against what a user had.
4. Against the true branch's pixels, the same for the truth over every kept
   pixel (``gt_mask_mae_mm``): a perfect estimate of what the score
   estimates, so what such a score would pick is printed beside it.

Each pick count has its 95 % interval from resampling seeds.

Run: .venv/bin/python benchmarks/bench_quality.py [--spec benchmarks/specs/quality.yaml]
"""

from __future__ import annotations

import argparse
import itertools
import tempfile
from pathlib import Path

import numpy as np
from _ablate import ROOT, ablate_fresh, load_runs
from scipy.stats import spearmanr

SPEC = ROOT / "benchmarks" / "specs" / "quality.yaml"
# (label, per-branch truth, its frame average): over the score's own pixels, and over the true branch's
TRUTHS = (
    ("every kept pixel (gt_mask_mae_mm)", "gt_mask_mae_mm", "avg_gt_mask_mae_mm"),
    ("true-branch pixels (gt_branch_mae_mm)", "gt_branch_mae_mm", "avg_gt_branch_mae_mm"),
)
# (label, per-branch field, frame field, sign: +1 when lower is better)
MEASURES = (
    ("score (est_mask_mae_mm)", "est_mask_mae_mm", "avg_est_mask_mae_mm", 1),
    ("sigma_Z (sigma_z_mm)", "sigma_z_mm", "avg_sigma_z_mm", 1),
    ("support (higher is better)", "support", "avg_support", -1),
    # a perfect est_mask_mae_mm: how well knowing the kept pixels' error exactly picks by the true branch's
    ("the truth over every kept pixel (gt_mask_mae_mm)", "gt_mask_mae_mm", "avg_gt_mask_mae_mm", 1),
)


def seed_of(scene: str) -> str:
    """A scene's independent unit: its seed (``CONDITION-sSEED``), or the scene itself without seeds."""
    head, _, seed = scene.rpartition("-s")
    return f"s{seed}" if head and seed.isdigit() else scene


def branch_pairs(runs: dict[str, dict[str, dict]], field: str, truth: str) -> dict[str, list[tuple[float, float]]]:
    """Per scene, (measure, true error) of every branch of every version that has both."""
    pairs: dict[str, list[tuple[float, float]]] = {}
    for scene, versions in runs.items():
        pairs[scene] = [
            (float(b[field]), float(b[truth]))
            for metrics in versions.values()
            for b in metrics["branches"]
            if b.get(field) is not None and b.get(truth) is not None
        ]
    return pairs


def spearman(pairs: list[tuple[float, float]], sign: int) -> float:
    """Spearman of (sign · measure, true error) pairs; NaN for fewer than 3."""
    return float(spearmanr([sign * a for a, _ in pairs], [b for _, b in pairs]).statistic) if len(pairs) > 2 else float("nan")


def median_own(own: dict[str, float], scenes: list[str]) -> float:
    """The median of ``scenes``' own Spearman (``own``: each scene's)."""
    values = [own[s] for s in scenes if np.isfinite(own[s])]
    return float(np.median(values)) if values else float("nan")


def picks(runs: dict[str, dict[str, dict]], frame_field: str, sign: int, truth: str) -> list[tuple[str, str, str, float]]:
    """Per scene: the version the measure picks, the truly best by ``truth`` (a frame average), and the picked
    one's true error over the best's."""
    out = []
    for scene, versions in sorted(runs.items()):
        scored = {v: m[frame_field] for v, m in versions.items() if m.get(frame_field) is not None and m.get(truth) is not None}
        if not scored:
            continue
        picked = min(scored, key=lambda v: sign * scored[v])
        best = min(scored, key=lambda v: versions[v][truth])
        out.append((scene, picked, best, versions[picked][truth] / versions[best][truth]))
    return out


def interval(statistic, units: list[str], rng: np.random.Generator, resamples: int = 2000) -> tuple[float, float]:
    """95 % interval of ``statistic(units drawn)`` from resampling ``units`` (seeds)."""
    draws = [statistic([units[i] for i in rng.integers(0, len(units), len(units))]) for _ in range(resamples)]
    low, high = np.nanpercentile(draws, [2.5, 97.5])
    return float(low), float(high)


def report(runs: dict[str, dict[str, dict]]) -> None:
    scenes = sorted(runs)
    seeds = sorted({seed_of(s) for s in scenes})
    by_seed = {seed: [s for s in scenes if seed_of(s) == seed] for seed in seeds}
    versions = sorted({v for r in runs.values() for v in r})
    unscored = sum(m.get("unscored_branches") or 0 for r in runs.values() for m in r.values())
    branches = sum(len(m["branches"]) for r in runs.values() for m in r.values())
    print(f"{len(scenes)} scenes ({len(seeds)} seeds), versions {', '.join(versions)}; {unscored} of {branches} branch-versions unscored")
    print()
    print(
        "| true error over | measure | Spearman with the true error, pooled [95 %] | median of the scenes' own [95 %] "
        "| picks the best version [95 %] | mean regret | worst regret |"
    )
    print("|---|---|---:|---:|---:|---:|---:|")
    rng = np.random.default_rng(0)
    for (over, truth, truth_frame), (label, field, frame_field, sign) in itertools.product(TRUTHS, MEASURES):
        if field == truth:
            continue
        pairs = branch_pairs(runs, field, truth)
        own = {s: spearman(pairs[s], sign) for s in scenes}  # a resample draws scenes whole: each one's own, once
        rho, own_median = spearman([p for s in scenes for p in pairs[s]], sign), median_own(own, scenes)

        def pooled(drawn: list[str], pairs=pairs, sign=sign) -> float:
            return spearman([p for seed in drawn for s in by_seed[seed] for p in pairs[s]], sign)

        def drawn_median(drawn: list[str], own=own) -> float:
            return median_own(own, [s for seed in drawn for s in by_seed[seed]])

        p_low, p_high = interval(pooled, seeds, rng)
        o_low, o_high = interval(drawn_median, seeds, rng)
        chosen = picks(runs, frame_field, sign, truth_frame)
        hits = sum(p == b for _, p, b, _ in chosen)
        regret = [r - 1 for *_, r in chosen]
        hit = {scene: p == b for scene, p, b, _ in chosen}

        def share(drawn: list[str], hit=hit) -> float:
            drawn_scenes = [s for seed in drawn for s in by_seed[seed] if s in hit]
            return 100 * float(np.mean([hit[s] for s in drawn_scenes])) if drawn_scenes else float("nan")

        h_low, h_high = interval(share, seeds, rng)
        print(
            f"| {over} | {label} | {rho:+.3f} [{p_low:+.2f}, {p_high:+.2f}] | {own_median:+.3f} [{o_low:+.2f}, {o_high:+.2f}] | "
            f"{hits}/{len(chosen)} ({100 * hits / max(len(chosen), 1):.0f} % [{h_low:.0f}, {h_high:.0f}]) | "
            f"{100 * np.mean(regret):+.1f} % | {100 * np.max(regret):+.1f} % |"
        )
    print()
    print("Per scene, each version's avg_gt_branch_mae_mm (score in brackets); * the truly best, > the score's pick:")
    print()
    print("| scene | " + " | ".join(versions) + " |")
    print("|---|" + "---:|" * len(versions))
    chosen = {scene: (p, b) for scene, p, b, _ in picks(runs, "avg_est_mask_mae_mm", 1, "avg_gt_branch_mae_mm")}
    for scene in scenes:
        picked, best = chosen.get(scene, (None, None))
        cells = []
        for v in versions:
            m = runs[scene].get(v, {})
            true, score = m.get("avg_gt_branch_mae_mm"), m.get("avg_est_mask_mae_mm")
            mark = ("*" if v == best else "") + (">" if v == picked else "")
            cells.append(f"{mark}{true:.1f} ({score:.1f})" if true is not None and score is not None else "-")
        print(f"| {scene} | " + " | ".join(cells) + " |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--spec", type=Path, default=SPEC, help="an ablation spec of versions over scenes with truth")
    parser.add_argument("--out", type=Path, help="an existing ablation's out dir: report it, run nothing")
    args = parser.parse_args()
    if args.out is not None:
        report(load_runs(args.out))
        return
    with tempfile.TemporaryDirectory(prefix="bench-quality-") as tmp:
        out, seconds = ablate_fresh(args.spec, Path(tmp), None)
        runs = load_runs(out)
        print(f"dagpipe ablate {args.spec.name}: {seconds:.0f} s")
        report(runs)


if __name__ == "__main__":
    main()
