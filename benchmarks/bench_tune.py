"""Tuning V6's five depth-stage parameters: one cache for every trial against the same trials run alone.

Side by side in one run, on this machine:

1. ``dagpipe tune benchmarks/specs/tune_v6.yaml`` in a fresh process on an
   empty cache (40 trials on 4 training scenes, the held-out scenes and the
   slices after): wall time, and the share of stage runs the cache served.
2. The same trials' configurations (read back from the study) run as
   independent graph runs, each scene of each trial from an empty in-memory
   cache (no reuse), in one process: wall time of the trials alone.
3. The held-out improvement of the true error over the paper's defaults.

Run: .venv/bin/python benchmarks/bench_tune.py [--trials 40]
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
sys.path.insert(0, str(ROOT))
SPEC = ROOT / "benchmarks" / "specs" / "tune_v6.yaml"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=40)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-tune-") as tmp:
        tmp = Path(tmp)
        start = time.perf_counter()
        proc = subprocess.run(
            [
                sys.executable,
                "-m",
                "dagpipe",
                "tune",
                str(SPEC),
                "--trials",
                str(args.trials),
                "--json",
                "-q",
                "--cache",
                str(tmp / "cache"),
                "--out",
                str(tmp / "out"),
            ],
            capture_output=True,
            text=True,
            cwd=ROOT,
        )
        tuned_wall = time.perf_counter() - start
        if proc.returncode:
            raise SystemExit(proc.stderr)
        result = json.loads(proc.stdout)
        print(
            f"1. dagpipe tune, {result['trials']} trials: {tuned_wall:.1f} s wall; the cache served "
            f"{result['stage_runs_cached']} of {result['stage_runs']} stage runs "
            f"({100 * result['stage_runs_cached'] / result['stage_runs']:.0f} %)"
        )

        import optuna

        from dagpipe.cache import Cache
        from dagpipe.studies.tune import _Evaluator, load_tune_spec, scene_edits

        spec = load_tune_spec(SPEC)
        study_name = result["study"].split("(study ")[1].rstrip(")")
        study = optuna.load_study(study_name=study_name, storage=f"sqlite:///{tmp / 'cache' / 'tune' / 'tune_v6.db'}")
        from dagpipe.model.registry import registry

        start = time.perf_counter()
        for trial in study.trials:
            # every trial and scene from its own empty cache: nothing computed once serves another
            evaluate = _Evaluator(spec, Cache.memory(), registry())
            for scene in scene_edits(spec.scenes):
                evaluate(trial.params, [scene])
        alone = time.perf_counter() - start
        print(
            f"2. the same {len(study.trials)} trials x {len(spec.scenes.seeds)} scenes run alone: {alone:.1f} s "
            f"(the tuning, its held-out runs and slices included, took {tuned_wall / alone:.2f} of that)"
        )
        held = result["held_out"]
        train = result["train"]
        print(
            f"3. {' + '.join(spec.objective)}: training scenes {train['base']:.3f} (paper's defaults) -> {train['tuned']:.3f} "
            f"(tuned); held out {held['base']:.3f} -> {held['tuned']:.3f} ({100 * (held['tuned'] - held['base']) / held['base']:+.1f} %)"
        )
        print("best:", ", ".join(f"{k} = {v:.4g}" for k, v in result["best"].items()))
        print("importances:", ", ".join(f"{k} {v:.2f}" for k, v in result["importances"].items()))


if __name__ == "__main__":
    main()
