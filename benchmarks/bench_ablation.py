"""Ablation through one cache against every variant run separately (issue: ablation).

Both start from an empty cache and run as a user would, one process each:
``dagpipe ablate SPEC`` once, and then, for every variant of the spec, a
fresh process with its own empty cache that runs just that variant (with
its outputs exported, as the ablation exports them). Prints both wall
times and their ratio, and the stages each side ran.

Run: .venv/bin/python benchmarks/bench_ablation.py [--spec graphs/ablation_v6.yaml] [--scale 1.0]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

RUN_ONE = """
import sys, dagpipe
from dagpipe.studies.ablate import expand, load_spec
from dagpipe.model.registry import registry
variant = expand(load_spec(sys.argv[1]), registry())[int(sys.argv[2])]
result = dagpipe.run(variant.graph, cache=sys.argv[3], out_dir=sys.argv[4])
print(sum(s == "ran" for s in result.status.values()))
"""


def scaled_spec(spec: Path, scale: float, work: Path) -> Path:
    """The spec with its base graph extended to render the scene at ``scale``."""
    import yaml

    data = yaml.safe_load(spec.read_text())
    base = work / "base.yaml"
    base.write_text(
        yaml.safe_dump(
            {"extends": str((spec.parent / data["base"]).resolve()), "name": "base", "nodes": {"stereo": {"config": {"scale": scale}}}}
        )
    )
    data["base"] = base.name
    data["include"] = [str((spec.parent / p).resolve()) for p in data.get("include") or []]
    out = work / spec.name
    out.write_text(yaml.safe_dump(data))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--spec", default=str(ROOT / "graphs" / "ablation_v6.yaml"))
    parser.add_argument("--scale", type=float, default=1.0, help="scene scale (1.0: the default 1920x1080 scene)")
    args = parser.parse_args()
    python = sys.executable
    with tempfile.TemporaryDirectory(prefix="bench-ablation-") as tmp:
        work = Path(tmp)
        spec = scaled_spec(Path(args.spec), args.scale, work) if args.scale != 1.0 else Path(args.spec).resolve()

        start = time.perf_counter()
        proc = subprocess.run(
            [
                python,
                "-m",
                "dagpipe",
                "ablate",
                str(spec),
                "--json",
                "-q",
                "--cache",
                str(work / "c_ablate"),
                "--out",
                str(work / "o_ablate"),
            ],
            capture_output=True,
            text=True,
            check=True,
            cwd=ROOT,
        )
        ablate_s = time.perf_counter() - start
        rows = json.loads(proc.stdout)["variants"]

        separate_s, separate_ran = 0.0, 0
        for index, row in enumerate(rows):
            start = time.perf_counter()
            proc = subprocess.run(
                [python, "-c", RUN_ONE, str(spec), str(index), str(work / f"c_{index}"), str(work / f"o_{index}")],
                capture_output=True,
                text=True,
                check=True,
                cwd=ROOT,
            )
            separate_s += time.perf_counter() - start
            separate_ran += int(proc.stdout.split()[-1])
            print(f"  {row['name']:<24} alone {time.perf_counter() - start:6.1f} s", flush=True)

    ablate_ran = sum(r["ran"] for r in rows)
    print(f"spec {Path(args.spec).name}, scale {args.scale}: {len(rows)} variants")
    print(f"dagpipe ablate, one cache:        {ablate_s:7.1f} s  ({ablate_ran} stage runs)")
    print(f"each variant alone, empty caches: {separate_s:7.1f} s  ({separate_ran} stage runs)")
    print(f"ratio ablate / separately:        {ablate_s / separate_s:7.2f}  ({separate_s / ablate_s:.1f}x faster)")


if __name__ == "__main__":
    main()
