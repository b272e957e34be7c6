"""Each new frame where the robot runs it: a warm process, a live folder, a many-frame flight (issue: warm-frame speed).

One table per way frames arrive, every ratio against SGBM measured in the
same run (``--only`` picks some):

``warm``: V6 through the Python API on an in-memory cache
(``dagpipe.Cache.memory()``), a warm-up frame (seed 0: imports, numba's
compilation, OpenCV's first calls), then ``--frames`` new frames (seeds 1,
2, ...) at ``--scale``, figures left out. Every stage after the source runs
on each new frame; the synthetic scene's rendering (the ``stereo`` node) is
data, not pipeline, and is not counted. Printed: per stage the median
seconds over the new frames and its ratio to the same frames' SGBM (the
``disparity`` node), then the issue's goals: everything after disparity but
the ground-truth scoring <= 0.5 x SGBM; ``branch_geometry`` <= 0.1 x SGBM;
ground-truth scoring (``metrics``) <= 0.2 x SGBM. Stages with torch twins of
their kernels (a ``device`` field) run on ``--device`` (auto: a GPU when
torch sees one; there, everything after disparity should take <= 33 ms, video
rate).

``live``: ``dagpipe run graphs/examples/own_data.yaml --follow DIR --settle 0``
in its own process while this one writes ``--live-frames`` frames of the
scene (pairs and masks, each file moved into place by a rename, the right
image last) into DIR at a steady rate; per frame, from its files standing
still to its outputs (the geometry among them) written, against the same frames' SGBM
(their ``run.json``). The goal: median <= 1.5 x SGBM.

``flight``: ``dagpipe run graphs/flight_demo.yaml`` (8 frames) in a fresh
process on a fresh cache, with the local executor, a pool of 2
processes and a Dask LocalCluster of 2 (its start included): the first frame's latency (it pays the imports), the median
latency of the others and the frames per second after the first.

``floor``: ``import dagpipe``, ``dagpipe --help`` and the registry's load
(``dagpipe stages``) in new processes, with whether SciPy, numba or torch
were imported on the way.

Run: .venv/bin/python benchmarks/bench_frames.py [--only warm,live,flight,floor] [--frames 3] [--scale 1.0]
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import statistics
import subprocess
import sys
import tempfile
import time
import typing
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SOURCE, YARDSTICK, SCORING = "stereo", "disparity", "metrics"
GOALS = {"after disparity, scoring apart": 0.5, "branch_geometry": 0.1, SCORING: 0.2}
LIVE_GOAL = 1.5
GPU_GOAL_MS = 33


def _device_overrides(graph_file: str, device: str) -> tuple[dict[str, str], str]:
    """``node.device`` of every node whose stage has torch twins of its kernels (a ``device`` field taking
    ``cuda``), for ``device`` (auto: cuda when torch sees a GPU), and the device in words."""
    import torch

    import dagpipe
    from stages._config import KernelDevice

    chosen = ("cuda" if torch.cuda.is_available() else "cpu") if device == "auto" else device
    if chosen == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda: torch sees no GPU here")
    graph = dagpipe.load_graph(graph_file)
    twins = typing.get_args(KernelDevice)[0]  # the field type of the stages with torch twins (not the models')
    nodes = [
        node_id
        for node_id, node in graph.nodes.items()
        if "device" in type(node.config).model_fields and type(node.config).model_fields["device"].annotation == twins
    ]
    name = torch.cuda.get_device_name() if chosen == "cuda" else "the compiled CPU kernels"
    return {f"{n}.device": chosen for n in nodes}, f"{', '.join(nodes)} on {chosen} ({name})"


def _frame_seconds(frames: int, scale: float, graph_file: str, devices: dict[str, str]) -> list[dict[str, float]]:
    import dagpipe

    cache = dagpipe.Cache.memory()
    graph = dagpipe.load_graph(graph_file, overrides={"stereo.scale": scale, "stereo.seed": 0, **devices})
    targets = [n for n in graph.outputs if n != "figures"]
    dagpipe.run(graph, cache=cache, targets=targets)  # warm-up
    seconds = []
    for seed in range(1, frames + 1):
        graph = dagpipe.load_graph(graph_file, overrides={"stereo.scale": scale, "stereo.seed": seed, **devices})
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


def _warm(args: argparse.Namespace) -> None:
    devices, placed = _device_overrides(args.graph, args.device)
    frames = _frame_seconds(args.frames, args.scale, args.graph, devices)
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
    print(f"kernels: {placed}")
    print(f"{'stage':<24} {'s':>7} {'x SGBM':>7}")
    for node in nodes:
        print(f"{node:<24} {median[node]:7.3f} {median[node] / sgbm:7.2f}")
    print()
    print(f"{'goal':<32} {'s':>7} {'x SGBM':>7} {'target':>7}")
    for name, target in GOALS.items():
        ratio = totals[name] / sgbm
        print(f"{name:<32} {totals[name]:7.3f} {ratio:7.2f} {'<= ' + str(target):>7}{'' if ratio <= target else '  (not met)'}")
    if devices and next(iter(devices.values())) == "cuda":
        after = totals["after disparity, scoring apart"]
        print(f"on the GPU: after disparity {1000 * after:.1f} ms a frame (video rate: <= {GPU_GOAL_MS} ms)")


def _render_frames(count: int, scale: float, folder: Path) -> tuple[Path, float]:
    """Frames of the scene as a camera writes them, into ``folder``: ``<frame>_left.png``, ``_right.png``,
    ``_masks.json``; the calibration file and the scene's nearest depth (for the disparity's search range)."""
    import cv2

    import dagpipe

    cache = dagpipe.Cache.memory()
    near = float("inf")
    for seed in range(count):
        graph = dagpipe.load_graph("graphs/v6.yaml", overrides={"stereo.scale": scale, "stereo.seed": seed})
        result = dagpipe.run(graph, cache=cache, targets=["segment"])
        pair = result.output("stereo", "pair")
        name = f"f{seed:04d}"
        result.output("segment").export(folder, f"{name}_masks")
        for side, image in (("left", pair.left), ("right", pair.right)):
            cv2.imwrite(str(folder / f"{name}_{side}.png"), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
        calib = pair.calibration
        near = min(near, calib.fx * calib.baseline_mm / pair.max_disparity)
    calib_file = folder / "calib.yaml"
    calib_file.write_text(f"fx: {calib.fx}\nfy: {calib.fy}\ncx: {calib.cx}\ncy: {calib.cy}\nbaseline_mm: {calib.baseline_mm}\n")
    return calib_file, near


def _compute_seconds(run_json: Path, node: str) -> float:
    stage = next(s for s in json.loads(run_json.read_text())["stages"] if s["id"] == node)
    return float(stage["timings"]["compute"])


def _live(args: argparse.Namespace) -> None:
    import shutil
    import signal

    with tempfile.TemporaryDirectory(prefix="bench-live-") as tmp_name:
        tmp = Path(tmp_name)
        staged, camera = tmp / "staged", tmp / "camera"
        staged.mkdir()
        camera.mkdir()
        calib, near = _render_frames(args.live_frames + 1, args.scale, staged)
        command = [
            sys.executable, "-m", "dagpipe", "run", "graphs/examples/own_data.yaml", "--follow", str(camera),
            "--settle", "0", "--poll", "0.05", "--skip", "figures", "--cache", str(tmp / "cache"), "--out", str(tmp / "out"),
            "--set", "stereo.left=null", "--set", "stereo.right=null", "--set", f"stereo.calibration={calib}",
            "--set", f"stereo.min_depth_mm={near * 0.95:.1f}", "--set", f"segment.path={camera}/{{frame}}_masks.json",
        ]  # fmt: skip
        env = {**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": str(args.threads)}
        live = subprocess.Popen(command, cwd=ROOT, stderr=subprocess.PIPE, text=True, env=env)
        names = sorted(p.name.removesuffix("_left.png") for p in staged.glob("*_left.png"))

        def put(name: str) -> None:  # as a camera that writes each file whole and then moves it into place
            for suffix in ("_masks.json", "_left.png", "_right.png"):
                part = camera / f".{name}{suffix}.part"
                shutil.copyfile(staged / f"{name}{suffix}", part)
                os.replace(part, camera / f"{name}{suffix}")

        def wait_for(name: str) -> float:
            start = time.perf_counter()
            while True:
                line = live.stderr.readline()
                if not line:
                    raise SystemExit(f"the live run ended before frame {name}")
                if line.startswith("error:"):
                    raise SystemExit(line)
                if line.startswith(f"frame {name}:"):
                    return time.perf_counter() - start

        put(names[0])
        wait_for(names[0])  # the warm-up: imports, compilation
        period = 0.0
        for name in names[1:]:
            start = time.perf_counter()
            put(name)
            took = wait_for(name)
            period = max(period, 1.5 * took)  # a steady rate the run keeps up with: each frame arrives to an idle run
            time.sleep(max(0.0, period - (time.perf_counter() - start)))
        live.send_signal(signal.SIGINT)
        live.communicate(timeout=120)
        # the writer and the run share this machine's clock: every frame has its since_files_s
        records = json.loads((tmp / "out" / "dataset.json").read_text())["frames"][1:]
        since = [float(f["since_files_s"]) for f in records]
        sgbm = [_compute_seconds(tmp / "out" / f["name"] / "run.json", YARDSTICK) for f in records]
    ratio = statistics.median(s / d for s, d in zip(since, sgbm))
    print(f"live (--follow --settle 0 --poll 0.05), {len(records)} frames at scale {args.scale}, one every ~{period:.1f} s")
    print(f"{'files still -> outputs written':<32} {statistics.median(since):7.3f} s median, {max(since):.3f} s at most")
    print(f"{'the same frames SGBM':<32} {statistics.median(sgbm):7.3f} s median")
    print(f"{'ratio (median of frames)':<32} {ratio:7.2f}  target <= {LIVE_GOAL}{'' if ratio <= LIVE_GOAL else '  (not met)'}")


def _flight(args: argparse.Namespace) -> None:
    print(f"flight: graphs/flight_demo.yaml, 8 frames at scale {args.flight_scale}, a fresh process and cache each")
    print(f"{'executor':<22} {'wall':>7} {'first':>7} {'median':>7} {'max':>7} {'frames/s':>9}")
    executors = {
        "local": [],
        "processes, 2 workers": ["--executor", "processes", "--workers", "2"],
        "dask, 2 workers": ["--executor", "dask", "--workers", "2"],
    }
    for name, extra in executors.items():
        with tempfile.TemporaryDirectory(prefix="bench-flight-") as tmp:
            start = time.perf_counter()
            proc = subprocess.run(
                [sys.executable, "-m", "dagpipe", "run", "graphs/flight_demo.yaml", "--set", f"stereo.scale={args.flight_scale}",
                 *extra, "--json", "-q", "--cache", f"{tmp}/cache", "--out", f"{tmp}/out"],
                capture_output=True, text=True, cwd=ROOT, check=True,
            )  # fmt: skip
            wall = time.perf_counter() - start
        timing = json.loads(proc.stdout)["timing"]
        print(
            f"{name:<22} {wall:7.1f} {timing['first_latency_s']:7.2f} {timing['median_latency_s']:7.2f} "
            f"{timing['max_latency_s']:7.2f} {timing['frames_per_s']:9.3f}"
        )


def _floor(args: argparse.Namespace) -> None:
    print(f"{'fresh process':<32} {'s':>7}  imported")
    for name, code in {
        "import dagpipe": ["import dagpipe"],
        "dagpipe --help": ["import sys; sys.argv[0] = 'dagpipe'; from dagpipe.cli import main; main(['--help'])"],
        "dagpipe stages": ["from dagpipe.cli import main; main(['stages'])"],
    }.items():
        seconds, loaded = _fresh(code)
        print(f"{name:<32} {seconds:7.3f}  {', '.join(sorted(loaded)) or '-'}")


SECTIONS = {"warm": _warm, "live": _live, "flight": _flight, "floor": _floor}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", default=",".join(SECTIONS), help="the sections to run, of " + ", ".join(SECTIONS))
    parser.add_argument("--frames", type=int, default=3, help="warm: new frames after the warm-up")
    parser.add_argument("--live-frames", type=int, default=20, help="live: frames after the warm-up")
    parser.add_argument("--scale", type=float, default=1.0, help="warm, live: scene scale (1.0: 1920x1080)")
    parser.add_argument("--flight-scale", type=float, default=0.5, help="flight: scene scale")
    parser.add_argument("--graph", default="graphs/v6.yaml", help="warm: the graph")
    parser.add_argument(
        "--device", choices=["auto", "cpu", "cuda"], default="auto", help="warm: where stages with torch kernels run (auto: a GPU if any)"
    )
    parser.add_argument("--threads", type=int, default=2, help="torch threads (the default threading of a busy box is slow)")
    args = parser.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    logging.disable(logging.WARNING)  # the scene's branches warn of occluded silhouettes; not this benchmark's subject
    for index, name in enumerate(args.only.split(",")):
        if index:
            print()
        SECTIONS[name.strip()](args)


if __name__ == "__main__":
    main()
