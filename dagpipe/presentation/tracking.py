"""The MLflow tracker: every run's record (:mod:`dagpipe.execution.records`) as an MLflow run, where most
research groups already browse their experiments.

A hook (:mod:`dagpipe.execution.hooks`), registered as ``mlflow`` under the
``dagpipe.hooks`` entry points and chosen with ``--hook mlflow`` (or
``DAGPIPE_HOOKS=mlflow``). It writes wherever MLflow is pointed
(``MLFLOW_TRACKING_URI``: a server, ``sqlite:///mlflow.db``, a folder), into
the experiment named after the graph (``MLFLOW_EXPERIMENT_NAME`` overrides
it). For each run:

- tags: the dagpipe run id, its kind and status, the graph file, the code's
  commit and whether it was dirty;
- params: every node's resolved config as ``node.field`` (the values as the
  stages got them), and the command line's fields;
- metrics: the run's scalar metrics; for a dataset, each frame's value at
  step = the frame's position, and the mean over frames as ``mean.<name>``;
  a tuning's best value;
- artifacts: the record itself (``dagpipe_run.json``) and the HTML report of
  its out directory (``report/report.html``, with its charts) when it has one.

An ablation is a parent run with a nested run per variant, each with its
own params and metrics. A failed run is tracked too, with status FAILED.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any, Iterator, Mapping

from dagpipe.errors import InputError
from dagpipe.execution.hooks import Hook
from dagpipe.tables import numeric

__all__ = ["MlflowTracker"]

_PARAM_CHARS = 6000  # MLflow refuses longer parameter values (its limit: 6000 characters since 2.x)


def _flat(prefix: str, value: Any) -> Iterator[tuple[str, str]]:
    if isinstance(value, Mapping):
        for key, inner in value.items():
            yield from _flat(f"{prefix}.{key}", inner)
    else:
        text = json.dumps(value) if not isinstance(value, str) else value
        yield prefix, text[:_PARAM_CHARS]


def params_of(record: Mapping[str, Any]) -> dict[str, str]:
    """``node.field`` of every node's config (and the command line's fields, as written), as MLflow params: a
    record's ``nodes``, else its ``stages`` (an ablation's variant holds its own)."""
    configs = {n: v.get("config") for n, v in (record.get("nodes") or {}).items()} or {
        s["id"]: s.get("config") for s in record.get("stages") or [] if "id" in s
    }
    params = dict(kv for node, config in configs.items() for kv in _flat(node, config or {}))
    params.update(kv for name, value in (record.get("set") or {}).items() for kv in _flat(f"set.{name}", value))
    return params


def _metrics(values: Mapping[str, Any] | None) -> dict[str, float]:
    return {k: float(v) for k, v in numeric(values).items()}


class MlflowTracker(Hook):
    """Tracks every run in MLflow (see the module's docstring)."""

    name = "mlflow"

    def __init__(self) -> None:
        try:
            import mlflow  # lazy, for start-up: mlflow
        except ImportError as exc:
            raise InputError(f"the mlflow hook needs MLflow's client: pip install 'dagpipe[mlflow]' ({exc})", field="hook") from None
        self.mlflow = mlflow

    def run_finished(self, record: Mapping[str, Any]) -> None:
        mlflow = self.mlflow
        mlflow.set_experiment(os.environ.get("MLFLOW_EXPERIMENT_NAME") or str(record.get("graph")))
        status = "FINISHED" if record.get("status") == "ok" else "FAILED"
        with mlflow.start_run(run_name=f"{record.get('graph')}@{record['id']}") as run:
            mlflow.set_tags(self._tags(record))
            self._params(params_of(record))
            kind = record.get("kind")
            if kind == "frames":
                # the mean over frames under a name of its own: at step 0 beside the first frame's, it would be one
                # point of that metric's series, and MLflow's latest value would be the last frame's
                mlflow.log_metrics({f"mean.{k}": float(v["mean"]) for k, v in (record.get("aggregate") or {}).items() if "mean" in v})
                for step, frame in enumerate(record.get("frames") or []):
                    mlflow.log_metrics(_metrics(frame.get("metrics")), step=step)
            elif kind == "ablation":
                for variant in record.get("variants") or []:
                    with mlflow.start_run(run_name=str(variant.get("name")), nested=True):
                        self._params(params_of(variant))
                        mlflow.set_tags(
                            {"dagpipe.variant": variant.get("name"), "dagpipe.changes": "; ".join(variant.get("changes") or [])}
                        )
                        mlflow.log_metrics(_metrics(variant.get("metrics")))
                        mlflow.log_metrics({"ran": variant.get("ran", 0), "cached": variant.get("cached", 0)})
            elif kind == "tuning":
                tuning = record.get("tuning") or {}
                self._params({f"best.{k}": json.dumps(v) for k, v in (tuning.get("best") or {}).items()})
                mlflow.log_metrics(_metrics({"best_value": tuning.get("best_value"), "trials": tuning.get("trials")}))
            else:
                mlflow.log_metrics(_metrics(record.get("metrics")))
            mlflow.log_dict(dict(record), "dagpipe_run.json")
            self._report(record)
        if status != "FINISHED":
            mlflow.tracking.MlflowClient().set_terminated(run.info.run_id, status=status)

    def _tags(self, record: Mapping[str, Any]) -> dict[str, str]:
        tags = {
            "dagpipe.run_id": str(record["id"]),
            "dagpipe.kind": str(record.get("kind")),
            "dagpipe.status": str(record.get("status")),
            "dagpipe.graph_file": str(record.get("graph_file")),
        }
        if record.get("error"):
            tags["dagpipe.error"] = str(record["error"])[:5000]
        for code in record.get("code") or []:
            tags[f"dagpipe.commit.{Path(str(code.get('repository'))).name}"] = (
                f"{code.get('commit')}{' (dirty)' if code.get('dirty') else ''}"
            )
        return tags

    def _params(self, params: Mapping[str, str]) -> None:
        items = list(params.items())
        for start in range(0, len(items), 100):  # MLflow takes 100 params a call
            self.mlflow.log_params(dict(items[start : start + 100]))

    def _report(self, record: Mapping[str, Any]) -> None:
        """The HTML report of the run's out directory, when the run wrote one (a dataset's or an ablation's
        folder of runs, or one run's)."""
        out = record.get("out_dir")
        if not out or not Path(out).is_dir() or record.get("status") != "ok" or record.get("kind") == "tuning":
            return
        from dagpipe.presentation.report import write_report  # lazy, for start-up: matplotlib, plotly, jinja2

        with tempfile.TemporaryDirectory(prefix="dagpipe-mlflow-") as folder:
            page = write_report(out, Path(folder) / "report.html", title=f"{record.get('graph')} ({record['id']})")
            self.mlflow.log_artifacts(str(Path(page).parent), artifact_path="report")
