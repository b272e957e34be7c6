"""What a user runs, timed as a user runs it: ``dagpipe run`` in fresh processes on fresh caches.

Side by side in one run, on this machine:

1. V6 on the default scene (1920x1080) from an empty cache: per stage, its
   own compute against the cache's overhead (hashing the key and looking it
   up, loading inputs, storing outputs, from ``run.json``'s ``timings``);
   one frame after disparity (refinement, depth stages, point clouds,
   geometry, metrics; figures apart) against the same run's SGBM.
2. The cache against ``joblib.Memory`` on the same outputs: storing and
   loading each V6 stage's outputs (joblib: a cached function returning
   them, keyed by a small argument, so only its storage is timed).
3. The incremental re-run after ``--set adaptive_bilateral.alpha_d=2.0``
   (wall time of the process, figures included), into the same out
   directory as a user's re-run (outputs whose content did not change are
   not exported again).
4. The first run after install: the refinement stages with an empty numba
   cache against a warm one (``NUMBA_CACHE_DIR``).
5. Frames: ``graphs/flight_demo.yaml`` with ``--frames`` frames, the local
   executor against ``--executor processes --workers 2`` (throughput, and
   the outputs compared).

Run: .venv/bin/python benchmarks/bench_pipeline.py [--scale 1.0] [--frames 8] [--frames-scale 0.5] [--skip-cold]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

AFTER_DISPARITY = (
    "depth",
    "segment",
    "score_filter",
    "skeleton_erode",
    "color_validate",
    "component_clean",
    "overlap_resolve",
    "branch_depth",
    "mad_global",
    "spatial_consensus",
    "local_mad",
    "guided_filter",
    "adaptive_bilateral",
    "point_cloud",
    "branch_geometry",
    "metrics",
)


def dagpipe_run(graph: str, *args: str, cache: Path, out: Path, env: dict[str, str] | None = None) -> tuple[dict, float]:
    start = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-m", "dagpipe", "run", graph, *args, "--json", "-q", "--cache", str(cache), "--out", str(out)],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env={**os.environ, **(env or {})},
    )
    wall = time.perf_counter() - start
    if proc.returncode != 0:
        raise SystemExit(f"dagpipe run failed ({proc.returncode}):\n{proc.stderr}")
    return json.loads(proc.stdout), wall


def overhead(stage: dict) -> float:
    timings = stage.get("timings", {})
    return timings.get("key", 0.0) + timings.get("load", 0.0) + timings.get("store", 0.0)


def stage_table(summary: dict) -> tuple[dict[str, dict], float]:
    stages = {s["id"]: s for s in summary["stages"]}
    print(f"{'stage':<20} {'compute s':>10} {'overhead s':>11} {'overhead %':>11}")
    for name, s in stages.items():
        compute = s.get("timings", {}).get("compute", 0.0)
        cost = overhead(s)
        share = f"{100 * cost / compute:10.1f}%" if compute > 0 else f"{'-':>11}"
        print(f"{name:<20} {compute:10.3f} {cost:11.3f} {share}")
    return stages, stages["disparity"]["timings"]["compute"]


def joblib_comparison(cache: Path) -> None:
    import joblib

    import dagpipe
    from dagpipe.cache import open_store

    graph = dagpipe.load_graph(ROOT / "graphs" / "v6.yaml", {"stereo.scale": SCALE})
    result = dagpipe.run(graph, cache=cache)
    print(f"{'outputs of':<20} {'MB':>6} {'dagpipe store':>14} {'load':>7} {'joblib store':>13} {'load':>7}")
    totals = [0.0, 0.0, 0.0, 0.0]
    with tempfile.TemporaryDirectory(prefix="bench-joblib-") as tmp:
        store = open_store(Path(tmp) / "dagpipe")
        memory = joblib.Memory(Path(tmp) / "joblib", verbose=0)
        for index, (node_id, node) in enumerate(graph.nodes.items()):
            if node_id in ("stereo", "figures"):
                continue
            outputs = {port: result.output(node_id, port) for port in node.stage.outputs}
            from dagpipe.model.data import encode

            size = sum(a.nbytes for v in outputs.values() if v is not None for a in encode(v)[0].values()) / 1e6
            key = f"{index:032x}"
            start = time.perf_counter()
            info = store.save(key, outputs, {})
            put = time.perf_counter() - start
            start = time.perf_counter()
            for port in outputs:
                store.load(info, port)
            load = time.perf_counter() - start

            def produce(name: str, outputs=outputs) -> dict:
                return outputs

            cached = memory.cache(produce)
            start = time.perf_counter()
            cached(node_id)
            jstore = time.perf_counter() - start
            start = time.perf_counter()
            cached(node_id)
            jload = time.perf_counter() - start
            for k, v in enumerate((put, load, jstore, jload)):
                totals[k] += v
            print(f"{node_id:<20} {size:6.1f} {put * 1e3:11.1f} ms {load * 1e3:4.1f} ms {jstore * 1e3:10.1f} ms {jload * 1e3:4.1f} ms")
    print(
        f"{'all':<20} {'':>6} {totals[0] * 1e3:11.1f} ms {totals[1] * 1e3:4.1f} ms {totals[2] * 1e3:10.1f} ms {totals[3] * 1e3:4.1f} ms"
        f"   (dagpipe / joblib: store {totals[0] / totals[2]:.2f}, load {totals[1] / totals[3]:.2f})"
    )


SCALE = 1.0


def main() -> None:
    global SCALE
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scale", type=float, default=1.0, help="scene scale of parts 1-4 (1.0: 1920x1080)")
    parser.add_argument("--frames", type=int, default=8, help="frames of part 5 (0 skips it)")
    parser.add_argument("--frames-scale", type=float, default=0.5, help="scene scale of part 5")
    parser.add_argument("--skip-cold", action="store_true", help="leave out part 4 (it compiles the numba kernels)")
    args = parser.parse_args()
    SCALE = args.scale
    scale = ["--set", f"stereo.scale={args.scale}"]
    with tempfile.TemporaryDirectory(prefix="bench-pipeline-") as tmp:
        tmp = Path(tmp)
        print(f"1. V6, scale {args.scale}, empty cache, numba cache warm (a fresh `dagpipe run` process)")
        dagpipe_run("graphs/v6.yaml", *scale, cache=tmp / "warm", out=tmp / "out-warm")  # the numba cache is warm after this
        summary, wall = dagpipe_run("graphs/v6.yaml", *scale, cache=tmp / "cache", out=tmp / "out")
        stages, sgbm = stage_table(summary)
        frame = sum(stages[n]["seconds"] for n in AFTER_DISPARITY if n in stages)
        figures = stages["figures"]["seconds"]
        print(
            f"\nSGBM {sgbm:.3f} s; one frame after disparity {frame:.3f} s = {frame / sgbm:.2f} x SGBM; "
            f"figures {figures:.3f} s = {figures / sgbm:.2f} x SGBM; the whole process {wall:.2f} s"
        )
        print("\n2. the cache against joblib.Memory, the same outputs")
        joblib_comparison(tmp / "cache")
        print("\n3. incremental re-run: --set adaptive_bilateral.alpha_d=2.0")
        again, wall = dagpipe_run("graphs/v6.yaml", *scale, "--set", "adaptive_bilateral.alpha_d=2.0", cache=tmp / "cache", out=tmp / "out")
        ran = [s["id"] for s in again["stages"] if s["status"] == "ran"]
        print(f"{wall:.2f} s wall, {len(ran)} stages ran ({', '.join(ran)})")
        if not args.skip_cold:
            print("\n4. first run after install: V6 from an empty cache, the numba cache empty and warm")
            cold_dir = tmp / "numba-cold"
            _, cold = dagpipe_run(
                "graphs/v6.yaml",
                *scale,
                "--skip",
                "figures",
                cache=tmp / "c-cold",
                out=tmp / "o-cold",
                env={"NUMBA_CACHE_DIR": str(cold_dir)},
            )
            _, warm = dagpipe_run(
                "graphs/v6.yaml",
                *scale,
                "--skip",
                "figures",
                cache=tmp / "c-warm",
                out=tmp / "o-warm",
                env={"NUMBA_CACHE_DIR": str(cold_dir)},
            )
            print(f"numba cache empty {cold:.2f} s, warm {warm:.2f} s: compilation costs {cold - warm:.2f} s")
        if args.frames:
            print(f"\n5. frames: flight_demo, {args.frames} frames at scale {args.frames_scale}")
            sets = ["--set", f"stereo.frames={args.frames}", "--set", f"stereo.scale={args.frames_scale}"]
            results = {}
            for name, extra in (("local", []), ("processes, 2 workers", ["--executor", "processes", "--workers", "2"])):
                summary, wall = dagpipe_run(
                    "graphs/flight_demo.yaml", *sets, *extra, cache=tmp / f"frames-{name[:5]}", out=tmp / f"of-{name[:5]}"
                )
                results[name] = (summary, wall)
                print(f"{name:<22} {wall:7.2f} s  {args.frames / wall:.3f} frames/s")
            (local, lw), (pool, pw) = results.values()
            same = [f["metrics"] for f in local["frames"]] == [f["metrics"] for f in pool["frames"]]
            print(f"speed-up {lw / pw:.2f}x; outputs identical: {same}")
            # in one process, frame after frame: what a frame costs once the process is warm
            runs = [json.loads((tmp / "of-local" / f["name"] / "run.json").read_text()) for f in local["frames"]]
            steady = runs[1:] or runs
            frame = sum(sum(s["seconds"] for s in r["stages"] if s["id"] in AFTER_DISPARITY) for r in steady) / len(steady)
            sgbm = sum(next(s["timings"]["compute"] for s in r["stages"] if s["id"] == "disparity") for r in steady) / len(steady)
            figures = sum(next(s["seconds"] for s in r["stages"] if s["id"] == "figures") for r in steady) / len(steady)
            print(
                f"a warm process (frames 2-{len(runs)}): one frame after disparity {frame:.3f} s = {frame / sgbm:.2f} x its SGBM "
                f"({sgbm:.3f} s); figures {figures:.3f} s = {figures / sgbm:.2f} x SGBM"
            )


if __name__ == "__main__":
    main()
