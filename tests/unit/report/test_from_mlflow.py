"""MLflow runs -> eval tree: real MLflow (SQLite) runs, read back through the tables' reader."""

from __future__ import annotations

from pathlib import Path

import mlflow
import pytest

from pedpnp.report.evaldir import ReportError, discover, load_metrics
from pedpnp.report.from_mlflow import export


def _log(client: mlflow.MlflowClient, exp: str, variant: str, seed: int, ap: float, status: str):
    run = client.create_run(exp, tags={"experiment": variant, "seed": str(seed)})
    client.log_metric(run.info.run_id, "test/scene_avg_map", ap)
    client.log_metric(run.info.run_id, "test/motion_nll", float("nan"))
    client.log_metric(run.info.run_id, "val/scene_avg_map", 0.99)
    client.set_terminated(run.info.run_id, status=status)
    return run.info.run_id


def test_export_writes_one_metrics_file_per_finished_variant_seed(tmp_path: Path) -> None:
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = mlflow.MlflowClient(tracking_uri=uri)
    exp = client.create_experiment("sweep", artifact_location=str(tmp_path / "art"))
    client.set_terminated(client.create_run(exp).info.run_id)  # a parent: no test metrics
    _log(client, exp, "fcn", 0, 0.25, "FINISHED")
    _log(client, exp, "fcn", 1, 0.5, "FINISHED")
    rid = _log(client, exp, "sagnn", 0, 0.75, "FINISHED")
    _log(client, exp, "sagnn", 1, 0.1, "FAILED")  # not a result

    export(uri, "sweep", tmp_path / "eval")
    found = discover(tmp_path / "eval")
    assert {v: sorted(s) for v, s in found.items()} == {"fcn": [0, 1], "sagnn": [0]}
    m = load_metrics(found["sagnn"][0] / "metrics.json")
    assert m["scene_avg_map"] == 0.75 and m["run_id"] == rid
    assert m["motion_nll"] != m["motion_nll"]  # NaN written as null, read back as NaN
    assert "val/scene_avg_map" not in m and "scene_avg_map" in m

    _log(client, exp, "fcn", 0, 0.3, "FINISHED")
    with pytest.raises(ReportError, match="two finished runs for experiment fcn seed 0"):
        export(uri, "sweep", tmp_path / "eval2")
    export(uri, "sweep", tmp_path / "eval3", latest=True)
    assert load_metrics(tmp_path / "eval3/fcn/seed0/metrics.json")["scene_avg_map"] == 0.3
    with pytest.raises(ReportError, match="no experiment 'nope'"):
        export(uri, "nope", tmp_path / "eval4")
