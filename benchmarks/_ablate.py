"""A committed benchmark spec run as a user runs it: ``dagpipe ablate`` in a fresh process on a fresh cache."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def ablate_fresh(spec: Path, tmp: Path, seeds: int | None, *options: str, label: str = "") -> tuple[Path, float]:
    """Run ``spec`` with ``seeds`` seeds (None: the spec's own; its graphs' paths taken from here) into ``tmp``, with the command line's
    ``options`` on a cache of its own (``label`` tells several runs' caches and out dirs apart); the out dir and the
    seconds.

    Exits with ``dagpipe``'s own message when the run fails.
    """
    copy = tmp / spec.name
    text = spec.read_text()
    if seeds is not None:
        text, count = re.subn(r"seeds: \d+", f"seeds: {seeds}", text)
        if not count:
            sys.exit(f"{spec} gives its seeds as a list: it runs as written, without a number of seeds")
    copy.write_text(text.replace("../../graphs/", f"{ROOT}/graphs/"))
    out = tmp / f"out{label}"
    command = [sys.executable, "-m", "dagpipe", "ablate", str(copy), "--cache", str(tmp / f"cache{label}"), "--out", str(out), "-q"]
    start = time.perf_counter()
    done = subprocess.run([*command, *options], cwd=ROOT, capture_output=True, text=True)
    if done.returncode:
        sys.exit(done.stderr)
    return out, time.perf_counter() - start


def load_runs(out: Path) -> dict[str, dict[str, dict]]:
    """``{scene: {version: metrics}}`` from an ablation's out dir (``VERSION+SCENE`` per run)."""
    runs: dict[str, dict[str, dict]] = defaultdict(dict)
    for path in sorted(out.glob("*+*/metrics.json")):
        version, scene = path.parent.name.split("+", 1)
        runs[scene][version] = json.loads(path.read_text())
    return dict(runs)
