"""Tracking and fusion on the approach flight, judged against its ground truth, as a user runs it.

1. ``dagpipe run graphs/approach_demo.yaml`` in a fresh process on a fresh
   cache: per frame, the seconds of ``branch_tracks`` and ``track_fusion``
   against the frame's stage time after the source (disparity to metrics;
   the synthetic renderer stands in for a camera and is left out), and
   side by side with the same run's disparity stage (SGBM).
2. Over the flight's ``metrics.json``: identity switches (all true
   branches and the target), identity consistency, and the raw against the
   fused distance and diameter errors (median, 95th percentile), from
   :func:`stages.tracking._evaluation.flight_summary`, over all frames and
   after the first five (when the filters have history); and the
   fixed-lag smoother's distances (``--lag``, 3 frames) against the same
   (frame, track) pairs' raw and filtered ones. The goal: after the first
   five frames, the target's fused (or smoothed) 95th percentile at most
   half the raw one.
3. The re-run after a filter parameter changes (``--set
   track_fusion.motion_sigma_mm=12``): which stages ran, and its wall time.

Run: .venv/bin/python benchmarks/bench_tracking.py [--set NODE.FIELD=VALUE ...]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from stages.tracking._evaluation import JUDGED, SMOOTHED, flight_summary  # noqa: E402

GRAPH = ROOT / "graphs" / "approach_demo.yaml"
SOURCE, LEFT_OUT = "stereo", ("figures",)
SETTLE = 5  # frames before a filter has history enough to be judged
LABELS = {"cut_point": "axis line at the cut point"}


def _run(cache: Path, out: Path, sets: list[str]) -> float:
    command = [sys.executable, "-m", "dagpipe", "run", str(GRAPH), "--cache", str(cache), "--out", str(out), "-q"]
    for item in sets:
        command += ["--set", item]
    start = time.perf_counter()
    done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True)  # the stages' warnings are the demo's own
    if done.returncode:
        sys.exit(f"{' '.join(command)} failed:\n{done.stderr}")
    return time.perf_counter() - start


def _frames(out: Path) -> list[Path]:
    return sorted((p for p in out.iterdir() if (p / "run.json").is_file()), key=lambda p: p.name)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--set", action="append", default=[], metavar="NODE.FIELD=VALUE", help="passed to every run")
    parser.add_argument("--lag", type=int, default=3, help="track_fusion.smoother_lag of the runs (frames)")
    args = parser.parse_args()
    args.set = [f"track_fusion.smoother_lag={args.lag}", *args.set]
    with tempfile.TemporaryDirectory(prefix="bench-tracking-") as tmp:
        cache, out = Path(tmp) / "cache", Path(tmp) / "out"
        wall = _run(cache, out, args.set)
        frames = _frames(out)
        shares, latency, disparity, stage_time = [], [], [], []
        for frame in frames[1:]:  # the first frame has no track to associate with
            seconds = {s["id"]: s["seconds"] for s in json.loads((frame / "run.json").read_text())["stages"]}
            spent = seconds["branch_tracks"] + seconds["track_fusion"]
            stages = sum(v for k, v in seconds.items() if k != SOURCE and k not in LEFT_OUT)
            latency.append(spent * 1000)
            shares.append(spent / stages)
            disparity.append(seconds["disparity"] * 1000)
            stage_time.append(stages * 1000)
        metrics = [json.loads((f / "metrics.json").read_text()) for f in frames]
        summary, settled = flight_summary(metrics), flight_summary(metrics, skip=SETTLE)
        rerun_wall = _run(cache, out, [*args.set, "track_fusion.motion_sigma_mm=12"])
        ran = sorted({s["id"] for f in _frames(out) for s in json.loads((f / "run.json").read_text())["stages"] if s["status"] == "ran"})
    print(f"approach_demo: {len(frames)} frames in {wall:.1f} s (fresh process, fresh cache)\n")
    for title, table in (("all frames", summary), (f"after the first {SETTLE} frames", settled)):
        print(f"Errors against the truth, {title} (mm):\n")
        print("| error against the truth (mm) | raw median | fused median | raw p95 | fused p95 |")
        print("|---|---:|---:|---:|---:|")
        for scope, label in (("", "all branches"), ("target_", "target")):
            for q in JUDGED:
                cells = [table[f"{scope}{kind}_{q}_error_{stat}_mm"] for stat in ("median", "p95") for kind in ("raw", "fused")]
                print(
                    f"| {LABELS.get(q, q.replace('_', ' '))}, {label} | "
                    + " | ".join("—" if v is None else f"{v:.1f}" for v in cells)
                    + " |"
                )
        print()
    print(f"Fixed-lag smoother ({args.lag} frames late), after the first {SETTLE} frames, on the same (frame, track) pairs (mm):\n")
    print("| error against the truth (mm) | raw median | fused median | smoothed median | raw p95 | fused p95 | smoothed p95 |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for scope, label in (("", "all branches"), ("target_", "target")):
        for q in SMOOTHED:
            cells = [
                settled.get(f"{scope}{kind}_{q}_error_{stat}_mm")
                for stat in ("median", "p95")
                for kind in ("lagged_raw", "lagged_fused", "smoothed")
            ]
            print(f"| {q.replace('_', ' ')}, {label} | " + " | ".join("—" if v is None else f"{v:.1f}" for v in cells) + " |")
    print()
    print(
        f"- identity switches: {summary['id_switches']} over {summary['true_branches_tracked']} true branches; "
        f"on the target: {summary['target_id_switches']} in {summary['target_frames_tracked']} frames"
    )
    print(
        f"- identity consistency (tracks and true branches paired one to one): {summary['identity_consistency']:.3f}; "
        f"the target track is the true target's in {100 * summary['target_choice']:.0f} % of the frames"
    )
    print(
        f"- tracking + fusion per frame: median {statistics.median(latency):.1f} ms, "
        f"{100 * statistics.median(shares):.1f} % of the frame's stages after the source (max {100 * max(shares):.1f} %)"
    )
    print(
        f"- side by side, per frame (median): disparity (SGBM) {statistics.median(disparity):.1f} ms, all stages after the "
        f"source {statistics.median(stage_time):.0f} ms, tracking + fusion {statistics.median(latency):.1f} ms = "
        f"{statistics.median(latency) / statistics.median(disparity):.2f}x the disparity"
    )
    print(f"- re-run after --set track_fusion.motion_sigma_mm=12: {rerun_wall:.1f} s, stages that ran: {', '.join(ran)}")


if __name__ == "__main__":
    main()
