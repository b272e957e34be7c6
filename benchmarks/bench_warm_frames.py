"""Each new frame in a process that is already warm, against the same process's SGBM (issue: warm-frame speed).

A pruning drone, a live ``--follow`` run, a many-frame dataset and a notebook
run frames in one warm process. This benchmark is that process: V6 through
the Python API on an in-memory cache (``dagpipe.Cache.memory()``), a warm-up
frame (seed 0: imports, numba's compilation, OpenCV's first calls), then
``--frames`` new frames (seeds 1, 2, ...) of the pruner's scene at
``--scale``, figures left out. Every stage after the source runs on each new
frame; the synthetic scene's rendering (the ``stereo`` node) is data, not
pipeline, and is not counted.

Printed, per stage, the median seconds over the new frames and its ratio to
the same frames' SGBM (the ``disparity`` node), then the issue's goals:

- everything after disparity but the ground-truth scoring (mask refinement,
  depth stages, point clouds, branch geometry) <= 0.5 x SGBM;
- ``branch_geometry`` <= 0.1 x SGBM; ground-truth scoring (``metrics``)
  <= 0.2 x SGBM;

and the fresh-process floor: ``import dagpipe``, ``dagpipe --help`` and the
registry's load (``dagpipe stages``) in new processes, with whether SciPy,
numba or torch were imported on the way.

Run: .venv/bin/python benchmarks/bench_warm_frames.py [--frames 3] [--scale 1.0] [--threads 2]
"""

from __future__ import annotations

import argparse
import logging
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SOURCE, YARDSTICK, SCORING = "stereo", "disparity", "metrics"
GOALS = {"after disparity, scoring apart": 0.5, "branch_geometry": 0.1, SCORING: 0.2}


def _frame_seconds(frames: int, scale: float, graph_file: str) -> list[dict[str, float]]:
    import dagpipe

    cache = dagpipe.Cache.memory()
    graph = dagpipe.load_graph(graph_file, overrides={"stereo.scale": scale, "stereo.seed": 0})
    targets = [n for n in graph.outputs if n != "figures"]
    dagpipe.run(graph, cache=cache, targets=targets)  # warm-up
    seconds = []
    for seed in range(1, frames + 1):
        graph = dagpipe.load_graph(graph_file, overrides={"stereo.scale": scale, "stereo.seed": seed})
        result = dagpipe.run(graph, cache=cache, targets=targets)
        ran = {node: s for node, s in result.seconds.items() if result.status.get(node) == "ran"}
        assert YARDSTICK in ran, f"frame {seed}: the disparity did not run"
        seconds.append(ran)
    return seconds


def _fresh(code: list[str]) -> tuple[float, set[str]]:
    """Wall seconds of a new process running ``code`` (best of 3), and which heavy libraries it imported."""
    probe = "import atexit, sys; atexit.register(lambda: sys.stderr.write('\\nLOADED ' + ' '.join(sorted(m for m in ('scipy', 'numba', 'torch', 'zarr', 'cv2') if m in sys.modules)) + '\\n'))"
    best, loaded = float("inf"), set()
    for _ in range(3):
        start = time.perf_counter()
        proc = subprocess.run([sys.executable, "-c", f"{probe}\n{code[0]}", *code[1:]], capture_output=True, text=True, cwd=ROOT)
        best = min(best, time.perf_counter() - start)
        line = [x for x in proc.stderr.splitlines() if x.startswith("LOADED")]
        loaded = set(line[-1].split()[1:]) if line else set()
    return best, loaded


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=3, help="new frames after the warm-up")
    parser.add_argument("--scale", type=float, default=1.0, help="scene scale (1.0: 1920x1080)")
    parser.add_argument("--graph", default="graphs/v6.yaml")
    parser.add_argument("--threads", type=int, default=2, help="torch threads (the default threading of a busy box is slow)")
    args = parser.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    logging.disable(logging.WARNING)  # the scene's branches warn of occluded silhouettes; not this benchmark's subject
    frames = _frame_seconds(args.frames, args.scale, args.graph)
    nodes = sorted({n for f in frames for n in f} - {SOURCE}, key=lambda n: -statistics.median(f.get(n, 0.0) for f in frames))
    median = {n: statistics.median(f.get(n, 0.0) for f in frames) for n in nodes}
    sgbm = median[YARDSTICK]
    after = [n for n in nodes if n not in (YARDSTICK, SCORING)]
    totals = {
        "after disparity, scoring apart": statistics.median(sum(f.get(n, 0.0) for n in after) for f in frames),
        "branch_geometry": median.get("branch_geometry", 0.0),
        SCORING: median.get(SCORING, 0.0),
    }
    print(f"{args.graph} at scale {args.scale}, {args.frames} new frames in one warm process (median seconds, x SGBM)")
    print(f"{'stage':<24} {'s':>7} {'x SGBM':>7}")
    for node in nodes:
        print(f"{node:<24} {median[node]:7.3f} {median[node] / sgbm:7.2f}")
    print()
    print(f"{'goal':<32} {'s':>7} {'x SGBM':>7} {'target':>7}")
    for name, target in GOALS.items():
        ratio = totals[name] / sgbm
        print(f"{name:<32} {totals[name]:7.3f} {ratio:7.2f} {'<= ' + str(target):>7}{'' if ratio <= target else '  (not met)'}")
    print()
    print(f"{'fresh process':<32} {'s':>7}  imported")
    for name, code in {
        "import dagpipe": ["import dagpipe"],
        "dagpipe --help": ["import sys; sys.argv[0] = 'dagpipe'; from dagpipe.cli import main; main(['--help'])"],
        "dagpipe stages": ["from dagpipe.cli import main; main(['stages'])"],
    }.items():
        seconds, loaded = _fresh(code)
        print(f"{name:<32} {seconds:7.3f}  {', '.join(sorted(loaded)) or '-'}")


if __name__ == "__main__":
    main()
