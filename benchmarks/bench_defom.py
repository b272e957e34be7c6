"""DEFOM-Stereo forward time and peak memory.

CPU: vits at 256x320 and 540x960 with generated weights (the numbers do not
depend on the weight values). With a CUDA GPU: vitl at 1080x1920 with 32/8
iterations in fp32 and bf16.

Run: .venv/bin/python benchmarks/bench_defom.py [--threads 2]
"""

from __future__ import annotations

import argparse
import resource
import time

import numpy as np
import torch

from stages.disparity._defom.model import build_defom, defom_disparity
from stages.disparity._defom.weights import generated_state_dict, load_into


def pair(height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    left = rng.integers(0, 255, (height, width, 3), dtype=np.uint8)
    return left, np.roll(left, -8, axis=1)


def timed(model, left, right, iters, scale_iters, device, precision):
    if device == "cuda":
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
    start = time.perf_counter()
    with torch.inference_mode():
        defom_disparity(model, left, right, iters=iters, scale_iters=scale_iters, device=device, precision=precision)
    if device == "cuda":
        torch.cuda.synchronize()
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    model = load_into(build_defom("vits"), generated_state_dict(build_defom("vits", device="meta"))).eval()
    print(f"CPU, {args.threads} threads, vits:")
    for (h, w), schedules in (((256, 320), [(4, 2), (32, 8)]), ((540, 960), [(4, 2)])):
        left, right = pair(h, w)
        first = timed(model, left, right, 4, 2, "cpu", "float32")
        for iters, scale_iters in schedules:
            warm = timed(model, left, right, iters, scale_iters, "cpu", "float32")
            peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
            print(f"  {h}x{w} iters {iters}/{scale_iters}: {warm:6.2f} s warm (first call {first:.2f} s), peak RSS {peak:.0f} MiB")
    if torch.cuda.is_available():
        gpu = load_into(build_defom("vitl"), generated_state_dict(build_defom("vitl", device="meta"))).eval().to("cuda")
        left, right = pair(1080, 1920)
        for precision in ("float32", "bfloat16"):
            timed(gpu, left, right, 32, 8, "cuda", precision)
            seconds = timed(gpu, left, right, 32, 8, "cuda", precision)
            peak = torch.cuda.max_memory_allocated() / 2**30
            print(f"{torch.cuda.get_device_name()} vitl 1080x1920 32/8 {precision}: {seconds:.2f} s, peak {peak:.1f} GiB")
    else:
        print("no CUDA GPU here: the vitl 1080x1920 figures need one")


if __name__ == "__main__":
    main()
