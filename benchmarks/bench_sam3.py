"""SAM3 stage time on the CPU with a tiny randomly initialised model.

The tiny model is the one the tests build (hidden size 32, 128x128 input);
with real weights on a GPU machine, pass ``--model-path DIR`` to time the
real model at its own input size (1008 px).

Run: .venv/bin/python benchmarks/bench_sam3.py [--model-path DIR] [--repeat 5]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> None:
    import torch

    from stages.io.sources import SyntheticSceneConfig, synthetic_scene
    from stages.masks.sam3 import Sam3SegmentConfig, sam3

    parser = argparse.ArgumentParser()
    parser.add_argument("--model-path")
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    pair = synthetic_scene(SyntheticSceneConfig(scale=0.5))["pair"]
    with tempfile.TemporaryDirectory() as tmp:
        if args.model_path:
            model, label = args.model_path, f"model at {args.model_path}"
        else:
            from tests.stages.masks.test_sam3 import _tiny_sam3

            model, label = str(_tiny_sam3(Path(tmp) / "tiny", presence_bias=50.0)), "tiny random SAM3 (hidden 32, 128 px)"
        config = Sam3SegmentConfig(model_path=model)
        start = time.perf_counter()
        sam3(config, pair)
        first = time.perf_counter() - start
        times = []
        for _ in range(args.repeat):
            start = time.perf_counter()
            masks = sam3(config, pair)
            times.append(time.perf_counter() - start)
    print(
        f"{label}, {pair.shape[1]}x{pair.shape[0]} image, {args.threads} threads: first call {first:.2f} s "
        f"(loads the model), then {statistics.median(times) * 1e3:.0f} ms median, {len(masks)} masks"
    )


if __name__ == "__main__":
    main()
