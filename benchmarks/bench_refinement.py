"""Per-stage time of V6's refinement against OpenCV SGBM (issue: fast refinement).

Builds a 1920x1080 frame with 12 branch masks of realistic size (curved and
slanted bands 25-120 px wide and 400-1200 px long, some crossing, some with a
foliage blob attached and grown past the branch's edge as a segmenter's
masks are), a textured RGB image, a noisy depth map with outliers and NaN
holes, and a textured stereo pair. It then runs V6's refinement chain through
the stage functions themselves (``score_filter`` to ``adaptive_bilateral``,
with the configs of ``graphs/v6.yaml``), so every stage does exactly the work
it does in a graph run, crops and full-frame colour conversions included, and
times OpenCV StereoSGBM (SGBM_3WAY, 256 disparities, block size 5, the
project's default P1/P2) on the pair in the same process.

The chain is run once before timing, which compiles the numba kernels (or
loads them from numba's cache); that first call is reported separately.
Each figure is the best of ``--repeat`` runs, first with one thread for
OpenCV and numba, then with their default thread counts; wall and CPU times
are printed (CPU time shows the work when other processes share the cores),
and each chain run is paired with an SGBM run for the median ratio.

Run: .venv/bin/python benchmarks/bench_refinement.py [--repeat N]
For a cold JIT compile: NUMBA_CACHE_DIR=$(mktemp -d) .venv/bin/python ...
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from stages.depth import denoise  # noqa: E402
from stages.depth.conversion import BranchDepthConfig, branch_depth  # noqa: E402
from stages.masks import refine, segment  # noqa: E402
from stages.types import Calibration, Depth, MaskSet, StereoPair  # noqa: E402

HEIGHT, WIDTH = 1080, 1920
BRANCHES = 12
FX, BASELINE_MM = 1120.0, 63.0  # the paper's ZED Mini


# --------------------------------------------------------------------------
# the synthetic frame


def _texture(rng: np.random.Generator, shape: tuple[int, int], scales=(2, 6, 20)) -> np.ndarray:
    """Zero-mean fractal noise of unit-ish amplitude."""
    total = np.zeros(shape, np.float32)
    for scale in scales:
        layer = cv2.GaussianBlur(rng.standard_normal(shape).astype(np.float32), (0, 0), scale)
        total += layer / (layer.std() + 1e-6)
    return total / len(scales)


def _centreline(rng: np.random.Generator, k: int) -> np.ndarray:
    """A gently curved polyline of 400-1200 px leaving a trunk near the middle.

    Branches alternate sides and are spread down the trunk, so only some
    cross or touch, as in a pruning view.
    """
    length = rng.uniform(400, 1200)
    side = 1.0 if k % 2 == 0 else -1.0
    droop = rng.uniform(-0.6, 0.6)
    angle = droop if side > 0 else math.pi - droop
    start = np.array([WIDTH / 2 + side * rng.uniform(0, 60), 60 + (k + rng.random()) * (HEIGHT - 120) / BRANCHES])
    bend = rng.uniform(-0.8, 0.8) / length  # curvature, radians per px
    steps = np.linspace(0, length, 80)
    heading = angle + bend * steps
    return start + np.cumsum(np.stack([np.cos(heading), np.sin(heading)], 1) * (steps[1] - steps[0]), 0)


def build_scene(seed: int = 0):
    """Left/right images, depth, calibration and SAM-like masks with scores."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[:HEIGHT, :WIDTH].astype(np.float32)
    # Background: far foliage and sky, textured, about 6 m away.
    tex = _texture(rng, (HEIGHT, WIDTH))
    image = np.empty((HEIGHT, WIDTH, 3), np.float32)
    image[..., 0] = 70 + 25 * tex
    image[..., 1] = 110 + 35 * tex
    image[..., 2] = 80 + 20 * tex
    depth = (6000 + 400 * _texture(rng, (HEIGHT, WIDTH), (40,))).astype(np.float32)

    masks = np.zeros((BRANCHES, HEIGHT, WIDTH), bool)
    # Far branches are drawn first so nearer ones occlude them where they cross.
    near = np.sort(rng.uniform(900, 2200, BRANCHES))[::-1]
    for k in range(BRANCHES):
        line = _centreline(rng, k)
        width = rng.uniform(25, 120)
        visible = np.zeros((HEIGHT, WIDTH), np.uint8)
        pts = np.round(line).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(visible, [pts], False, 1, thickness=max(int(width - 6), 3))
        grown = np.zeros_like(visible)
        cv2.polylines(grown, [pts], False, 1, thickness=int(width))
        mask = grown.astype(bool)
        if k % 3 == 0:  # a foliage clump touching the branch, claimed by the mask
            i = int(rng.integers(10, 70))
            tangent = (line[i + 1] - line[i]) / np.linalg.norm(line[i + 1] - line[i])
            radius = int(rng.uniform(25, 60))
            centre = line[i] + np.array([-tangent[1], tangent[0]]) * (width / 2 + 0.5 * radius)
            blob = np.zeros_like(visible)
            cv2.circle(blob, tuple(int(v) for v in centre), radius, 1, -1)
            blob = blob.astype(bool) & ~visible.astype(bool)
            image[blob] = (60, 140 + 30 * rng.random(), 55)
            depth[blob] = near[k] + rng.uniform(100, 400)
            mask |= blob
        on = visible.astype(bool)
        bark = _texture(rng, (HEIGHT, WIDTH), (1.5, 4))[on]
        image[on] = np.stack([120 + 30 * bark, 85 + 22 * bark, 55 + 15 * bark], 1)
        # Depth along the branch: a slanted plane, 1-2 m away.
        slope = rng.uniform(-0.4, 0.4, 2)
        plane = near[k] + slope[0] * (xx[on] - line[0, 0]) + slope[1] * (yy[on] - line[0, 1])
        depth[on] = np.clip(plane, 600, 4000)
        masks[k] = mask

    # Stereo noise grows with Z^2 (0.25 px of disparity), plus gross outliers
    # and holes where matching failed.
    depth += rng.standard_normal(depth.shape).astype(np.float32) * depth**2 / (FX * BASELINE_MM) * 0.25
    spikes = rng.random(depth.shape) < 0.03
    depth[spikes] += rng.choice([-1.0, 1.0], spikes.sum()) * rng.uniform(50, 500, spikes.sum())
    holes = cv2.GaussianBlur(rng.random((HEIGHT, WIDTH)).astype(np.float32), (0, 0), 3)
    depth[holes > np.quantile(holes, 0.95)] = np.nan
    depth[rng.random(depth.shape) < 0.02] = np.nan

    left = np.clip(image + rng.normal(0, 4, image.shape), 0, 255).astype(np.uint8)
    disparity = FX * BASELINE_MM / np.nan_to_num(depth, nan=6000.0)
    right = cv2.remap(left, xx + disparity.astype(np.float32), yy, cv2.INTER_LINEAR)
    calibration = Calibration(fx=FX, fy=FX, cx=WIDTH / 2, cy=HEIGHT / 2, baseline_mm=BASELINE_MM)
    stereo = StereoPair(left, right, calibration, "bench")
    scores = rng.uniform(0.75, 0.98, BRANCHES).astype(np.float32)
    mask_set = MaskSet(masks, scores, np.arange(BRANCHES, dtype=np.int32))
    return stereo, Depth(depth.astype(np.float32)), mask_set


# --------------------------------------------------------------------------
# the chain, stage by stage


def run_chain(stereo: StereoPair, depth: Depth, masks: MaskSet) -> dict[str, tuple[float, float]]:
    """Run V6's refinement once; (wall, CPU) seconds per stage, in graph order."""
    times: dict[str, tuple[float, float]] = {}

    def timed(name, fn, *args):
        start, cpu = time.perf_counter(), time.process_time()
        out = fn(*args)
        times[name] = (time.perf_counter() - start, time.process_time() - cpu)
        return out

    kept = timed("score_filter", segment.score_filter, segment.ScoreFilterConfig(threshold=0.7), masks)
    m = timed("skeleton_erode", refine.skeleton_erode, refine.SkeletonErodeConfig(radius=15), kept)
    m = timed(
        "color_validate",
        refine.color_validate,
        refine.ColorValidateConfig(core_radius=25, tau_m=3.5, eps=0.001),
        m,
        stereo,
        kept,
    )
    m = timed("component_clean", refine.component_clean, refine.ComponentCleanConfig(min_fraction=0.01), m)
    m = timed("overlap_resolve", refine.overlap_resolve, refine.ColorModelConfig(), m, stereo)
    entering = timed("branch_depth", branch_depth, BranchDepthConfig(), depth, m)
    b = timed("mad_global", denoise.mad_global, denoise.MadGlobalConfig(tau_mad=3.5, max_rounds=3), entering)
    b = timed(
        "spatial_consensus",
        denoise.spatial_consensus,
        denoise.SpatialConsensusConfig(window=11, gamma=2.0, min_consensus=0.3),
        b,
    )
    b = timed("local_mad", denoise.local_mad, denoise.LocalMadConfig(window=7, tau_l=3.0), b)
    b = timed(
        "guided_filter",
        denoise.guided_filter,
        denoise.GuidedFilterConfig(radius=4, eps=0.01, weights=(0.4, 0.3, 0.15, 0.15)),
        b,
        stereo,
    )
    timed(
        "adaptive_bilateral",
        denoise.adaptive_bilateral,
        denoise.AdaptiveBilateralConfig(alpha_d=1.5, sigma_s=7.0),
        b,
        entering,
    )
    return times


def sgbm(stereo: StereoPair) -> tuple[float, float]:
    block, channels = 5, 3
    matcher = cv2.StereoSGBM_create(
        minDisparity=0,
        numDisparities=256,
        blockSize=block,
        P1=8 * channels * block**2,
        P2=32 * channels * block**2,
        disp12MaxDiff=1,
        preFilterCap=63,
        uniquenessRatio=10,
        speckleWindowSize=100,
        speckleRange=2,
        mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )
    start, cpu = time.perf_counter(), time.process_time()
    matcher.compute(stereo.left, stereo.right)
    return time.perf_counter() - start, time.process_time() - cpu


def _describe(stereo, masks) -> None:
    refined = refine.skeleton_erode(refine.SkeletonErodeConfig(radius=15), masks)
    boxes = masks.boxes
    areas = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    print(
        f"frame {WIDTH}x{HEIGHT}, {len(masks)} masks: {masks.masks.sum(axis=(1, 2)).mean():.0f} px "
        f"on average in bounding boxes of {areas.mean():.0f} px "
        f"({refined.masks.sum(axis=(1, 2)).mean():.0f} px after skeleton_erode); "
        f"{int((masks.masks.sum(axis=0) > 1).sum())} px claimed by two or more masks"
    )


def measure(label: str, threads: int | None, scene, repeat: int) -> None:
    import numba

    default_threads = numba.config.NUMBA_NUM_THREADS
    cv2.setNumThreads(-1 if threads is None else threads)
    numba.set_num_threads(default_threads if threads is None else threads)
    best: dict[str, list[float]] = {}
    matcher = [math.inf, math.inf]
    ratios = []
    # Each chain run is paired with an SGBM run, so that both see the same
    # machine load (other processes on shared cores).
    for _ in range(repeat):
        chain = run_chain(*scene)
        for name, seconds in chain.items():
            best[name] = [min(a, b) for a, b in zip(best.get(name, (math.inf,) * 2), seconds)]
        sgbm_s = sgbm(scene[0])
        matcher = [min(a, b) for a, b in zip(matcher, sgbm_s)]
        ratios.append(sum(wall for wall, _ in chain.values()) / sgbm_s[0])
    total = [sum(t[i] for t in best.values()) for i in range(2)]
    print(f"\n{label} (OpenCV {cv2.getNumThreads()}, numba {numba.get_num_threads()}), best of {repeat}, wall ms (CPU ms, all threads):")
    for name, (wall, cpu) in best.items():
        print(f"  {name:<20s} {1e3 * wall:8.1f}  ({1e3 * cpu:7.1f})")
    print(f"  {'refinement total':<20s} {1e3 * total[0]:8.1f}  ({1e3 * total[1]:7.1f})")
    print(f"  {'SGBM 3-way, 256 d':<20s} {1e3 * matcher[0]:8.1f}  ({1e3 * matcher[1]:7.1f})")
    print(
        f"  ratio refinement / SGBM: {total[0] / matcher[0]:.2f} (best times), "
        f"{statistics.median(ratios):.2f} (median of paired runs); goal <= 0.50"
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args(argv)
    scene = build_scene()
    _describe(scene[0], scene[2])
    start = time.perf_counter()
    first = sum(wall for wall, _ in run_chain(*scene).values())
    warm = sum(wall for wall, _ in run_chain(*scene).values())
    print(
        f"warm-up: the first chain run took {1e3 * first:.0f} ms, the second "
        f"{1e3 * warm:.0f} ms: about {1e3 * (first - warm):.0f} ms of one-off JIT "
        f"compilation (or numba cache loading); the timings below exclude it "
        f"(warm-up {time.perf_counter() - start:.1f} s)"
    )
    measure("1 thread", 1, scene, args.repeat)
    measure("default threads", None, scene, args.repeat)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
