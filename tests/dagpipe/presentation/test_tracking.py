"""The MLflow tracker (dagpipe/presentation/tracking.py), through its entry point, against a real local MLflow
store: a run's params, metrics, tags and report; an ablation's variants as nested runs; a failed run."""

from __future__ import annotations

import pytest

import dagpipe
from dagpipe.cli import main
from tests.conftest import write
from tests.dagpipe.model.test_graph_files import CHAIN

mlflow = pytest.importorskip("mlflow")

CHAIN_METRICS = CHAIN + "metrics: summary\n"


@pytest.fixture
def tracking(tmp_path, monkeypatch) -> "mlflow.tracking.MlflowClient":
    monkeypatch.chdir(tmp_path)  # MLflow's artifacts go to ./mlruns of the working folder
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'mlflow.db'}")
    monkeypatch.delenv("MLFLOW_EXPERIMENT_NAME", raising=False)
    mlflow.set_tracking_uri(f"sqlite:///{tmp_path / 'mlflow.db'}")
    yield mlflow.tracking.MlflowClient()
    mlflow.set_tracking_uri(None)


def _runs(client, experiment: str) -> list:
    found = client.get_experiment_by_name(experiment)
    assert found is not None, f"no experiment {experiment!r}"
    return client.search_runs([found.experiment_id], order_by=["attributes.start_time ASC"])


def test_a_run_is_tracked_with_its_params_metrics_and_report(tracking, tmp_path, cache_dir, capsys):
    graph = write(tmp_path / "chain.yaml", CHAIN_METRICS)
    out = tmp_path / "out"
    code = main(["run", str(graph), "--cache", str(cache_dir), "--out", str(out), "-q", "--set", "scale.factor=5", "--hook", "mlflow"])
    assert code == 0, capsys.readouterr().err
    record = next(dagpipe.open_cache(cache_dir).runs.records())
    (run,) = _runs(tracking, "chain")
    assert run.info.run_name == f"chain@{record['id']}" and run.info.status == "FINISHED"
    assert run.data.tags["dagpipe.run_id"] == record["id"] and run.data.tags["dagpipe.kind"] == "run"
    assert run.data.params["scale.factor"] == "5.0" and run.data.params["set.scale.factor"] == "5.0"
    assert run.data.metrics["sum"] == pytest.approx(record["metrics"]["sum"])
    artifacts = {a.path for a in tracking.list_artifacts(run.info.run_id)} | {
        a.path for a in tracking.list_artifacts(run.info.run_id, "report")
    }
    assert {"dagpipe_run.json", "report/report.html"} <= artifacts


def test_an_ablation_is_a_parent_run_with_a_run_per_variant(tracking, tmp_path, cache_dir, monkeypatch):
    write(tmp_path / "chain.yaml", CHAIN_METRICS)
    spec = write(tmp_path / "spec.yaml", f"name: factors\nbase: {tmp_path / 'chain.yaml'}\nsweeps:\n  - scale.factor: [2, 4]\n")
    monkeypatch.setenv("DAGPIPE_HOOKS", "mlflow")
    assert main(["ablate", str(spec), "--cache", str(cache_dir), "--out", str(tmp_path / "out"), "-q"]) == 0
    runs = _runs(tracking, "factors")
    parents = [r for r in runs if "mlflow.parentRunId" not in r.data.tags]
    children = [r for r in runs if "mlflow.parentRunId" in r.data.tags]
    assert len(parents) == 1 and parents[0].data.tags["dagpipe.kind"] == "ablation"
    assert sorted(r.info.run_name for r in children) == ["base", "factor=2", "factor=4"]
    assert all(r.data.tags["mlflow.parentRunId"] == parents[0].info.run_id for r in children)
    assert all("sum" in r.data.metrics for r in children)
    factors = {r.info.run_name: r.data.params["scale.factor"] for r in children}
    assert factors == {"base": "3.0", "factor=2": "2.0", "factor=4": "4.0"}


def test_a_failed_run_is_tracked_as_failed(tracking, tmp_path, cache_dir):
    graph = write(
        tmp_path / "fails.yaml",
        "name: fails\nnodes:\n  make: {stage: toy_make}\n  fail: {stage: toy_fail, inputs: {numbers: make}, config: {message: kaput}}\n",
    )
    assert main(["run", str(graph), "--cache", str(cache_dir), "-q", "--hook", "mlflow"]) == 1
    (run,) = _runs(tracking, "fails")
    assert run.info.status == "FAILED" and "kaput" in run.data.tags["dagpipe.error"]


def test_a_folder_store_works_too(tmp_path, cache_dir, monkeypatch):
    """MLflow's file store (a folder of runs; in maintenance since MLflow 3, which asks for MLFLOW_ALLOW_FILE_STORE)."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MLFLOW_ALLOW_FILE_STORE", "true")
    store = (tmp_path / "mlruns").as_uri()
    monkeypatch.setenv("MLFLOW_TRACKING_URI", store)
    mlflow.set_tracking_uri(store)
    try:
        graph = write(tmp_path / "chain.yaml", CHAIN_METRICS)
        assert main(["run", str(graph), "--cache", str(cache_dir), "-q", "--hook", "mlflow"]) == 0
        (run,) = _runs(mlflow.tracking.MlflowClient(), "chain")
        assert run.info.status == "FINISHED" and "sum" in run.data.metrics
    finally:
        mlflow.set_tracking_uri(None)


def test_a_dataset_logs_each_frame_at_its_step_and_the_mean_apart(tracking, tmp_path, cache_dir):
    graph = write(tmp_path / "sizes.yaml", CHAIN_METRICS.replace("{n: 16}", "{sizes: [4, 8, 16]}").replace("name: chain", "name: sizes"))
    assert main(["run", str(graph), "--cache", str(cache_dir), "-q", "--out", str(tmp_path / "out"), "--hook", "mlflow"]) == 0
    (run,) = _runs(tracking, "sizes")
    history = tracking.get_metric_history(run.info.run_id, "count")
    assert sorted((m.step, m.value) for m in history) == [(0, 4.0), (1, 8.0), (2, 16.0)]
    assert run.data.metrics["mean.count"] == pytest.approx(28 / 3)
