"""Running an ablation: every variant of a spec (:mod:`dagpipe.studies.spec`) through one cache, so
every distinct stage computation runs once across all of them, and their metrics side by side.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable

from dagpipe.cache import open_cache
from dagpipe.cache.runs import new_run_id
from dagpipe.errors import OutputError
from dagpipe.execution.compute import check_files
from dagpipe.execution.executors import ExecutorName, TLSFiles, run_frames
from dagpipe.execution.hooks import Hook, Hooks, RunStart
from dagpipe.execution.records import keep_record, record_of_run, recording, run_record
from dagpipe.execution.scheduler import FrameOutcome
from dagpipe.fileio import safe_component, write_text
from dagpipe.model.dataset import Frame
from dagpipe.studies.diff import diff, side_of_graph
from dagpipe.studies.spec import Spec, Variant, expand, is_spec, load_spec
from dagpipe.tables import columns_of, csv_text, render, scalars

__all__ = ["AblationResult", "Spec", "Variant", "expand", "is_spec", "load_spec", "run_ablation"]


@dataclass
class AblationResult:
    """What :func:`run_ablation` did: one row per variant (``name``, ``changes`` (the spec's edits),
    ``what_changed`` (the graph's differences from the first variant, :mod:`dagpipe.studies.diff`), ``metrics``,
    ``ran``, ``cached``, ``seconds``, ``dir``)."""

    rows: list[dict[str, Any]]
    run_id: str | None = None  # its record in the cache's runs

    def flat(self) -> list[dict[str, Any]]:
        """One table row per variant: what changed against the first (as ``dagpipe diff`` says it), its
        scalar metrics, what ran."""

        return [
            {
                "name": r["name"],
                "changes": r.get("what_changed") or "; ".join(r["changes"]) or "-",
                **scalars(r["metrics"]),
                "ran": r["ran"],
                "cached": r["cached"],
                "seconds": r["seconds"],
            }
            for r in self.rows
        ]

    def table(self, columns: list[str] | None = None) -> tuple[str, str]:
        """The text and Markdown tables of ``columns`` (default: every one), name and changes first."""

        flat = self.flat()
        columns = list(columns) if columns else columns_of(flat)
        for required in ("changes", "name"):
            if required not in columns:
                columns.insert(0, required)
        return render(flat, columns)

    def as_json(self) -> dict[str, Any]:
        return {"variants": self.rows}

    def write(self, out: Path, columns: list[str] | None = None) -> None:
        """``ablation.md`` (of ``columns``), ``ablation.json`` and ``ablation.csv`` (every column) in ``out``."""
        try:
            out.mkdir(parents=True, exist_ok=True)
            write_text(out / "ablation.md", self.table(columns)[1] + "\n")
            write_text(out / "ablation.json", json.dumps(self.as_json(), indent=1, allow_nan=True))
            write_text(out / "ablation.csv", csv_text(self.flat()))
        except OSError as exc:
            raise OutputError(f"cannot write the ablation tables: {exc.strerror or exc}", path=str(out)) from None


class _Ablation(Hooks):
    """The ablation's hooks, and its own bookkeeping as each variant ends (``ended``): that is the ablation's
    work, not a watcher's, so its errors are the ablation's (never a hook failure said and passed over)."""

    def __init__(self, hooks: Iterable[Hook], ended: Callable[[FrameOutcome], None]) -> None:
        super().__init__(hooks)
        self.ended = ended

    def frame_finished(self, outcome: FrameOutcome) -> None:
        self.ended(outcome)
        super().frame_finished(outcome)


def run_ablation(
    variants: list[Variant],
    store: Any,
    out: Path,
    *,
    hooks: Hook | Iterable[Hook] | None = None,
    metrics_only: bool = False,
    executor: ExecutorName = "local",
    workers: int | None = None,
    scheduler: str | None = None,
    tls: TLSFiles | None = None,
    name: str = "ablation",
) -> AblationResult:
    """Run every variant through ``store``, its outputs to ``out/<variant>``, after checking every
    variant's files (so a missing file stops the ablation before anything runs).

    The variants are the frames of one run of the scheduler (:func:`dagpipe.execution.executors.run_frames`):
    on ``executor`` ``processes`` or ``dask`` they run side by side, and a computation several variants
    share (the same key) runs once, whichever variants need it at the same time. A variant whose graph
    takes outputs of the previous frame (``previous:``) runs on its own, as the first frame of a flight.
    ``hooks`` hear each node and each variant as it ends (:mod:`dagpipe.execution.hooks`); the rows come
    back in the variants' order, each
    variant's ``seconds`` the time its nodes took (keying, lookups, computing, wherever they ran). A
    variant that fails stops the ablation with its error, once the variants running beside it are done.
    With ``metrics_only`` (a benchmark's hundreds of runs) each variant runs what its metrics need and
    exports only them. ``name`` (the spec's) names the ablation's record in the cache's runs, which holds
    each variant's row, stages and outputs.
    """
    for variant in variants:
        check_files(variant.graph)
    cache = open_cache(store)
    started, clock = time.time(), time.perf_counter()
    run_id = new_run_id(started)
    watch = _Ablation(Hooks.of(hooks).hooks, lambda outcome: ended(outcome))
    watch.run_started(RunStart(run_id, "ablation", name, len(variants), sum(len(v.graph.nodes) for v in variants)))
    first = side_of_graph(variants[0].graph, variants[0].name) if variants else None
    by_name = {v.name: v for v in variants}
    rows: dict[str, dict[str, Any]] = {}
    runs: dict[str, dict[str, Any]] = {}  # each variant's stages and outputs, for the record

    def ended(outcome: FrameOutcome) -> None:
        if outcome.result is None:
            return
        variant, result = by_name[outcome.name], outcome.result
        ran = sum(1 for s in result.status.values() if s == "ran")
        assert first is not None
        what = "the first variant" if variant is variants[0] else diff(first, side_of_graph(variant.graph, variant.name)).summary()
        rows[variant.name] = {
            "name": variant.name,
            "changes": list(variant.changes),
            "what_changed": what,
            "metrics": result.metrics,
            "ran": ran,
            "cached": len(result.status) - ran,
            "seconds": round(sum(r.seconds for r in result.reports.values()), 3),
            "dir": safe_component(variant.name),
        }
        runs[variant.name] = record_of_run(result)
        watch.variant_finished(rows[variant.name])

    def record(error: str | None = None) -> dict[str, Any]:
        variants_run = [{**runs[n], **row} for n, row in rows.items()]
        files = [variants[0].graph.file] if variants and variants[0].graph.file else []
        seconds = time.perf_counter() - clock
        return run_record(run_id, "ablation", name, started, seconds, files=files, error=error, variants=variants_run, out_dir=str(out))

    chained = [[v] for v in variants if v.graph.takes_previous]
    together = [v for v in variants if not v.graph.takes_previous]
    # a variant failed, the cluster would not start, Ctrl-C: recorded, and said
    with recording(cache, record, watch) as run_log:
        for group in ([together] if together else []) + chained:
            targets = {v.name: ([v.graph.metrics] if metrics_only and v.graph.metrics else None) for v in group}
            done = run_frames(
                [Frame(v.name, v.graph) for v in group],
                cache,
                executor=executor,
                workers=workers,
                scheduler=scheduler,
                targets=targets,
                out_dir=out,
                hooks=watch,  # the same hooks through every group: one that failed stays left out
                tls=tls,
                record=False,
            )
            failed = next((f for f in done.frames if not f.ok), None)
            if failed is not None:
                raise failed.failure()
    result = AblationResult([rows[v.name] for v in variants])
    result.run_id = keep_record(cache, record, run_log, watch)
    return result
