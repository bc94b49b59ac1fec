"""Learning curves from an MLflow experiment: one line per variant, values as logged."""

from __future__ import annotations

import csv
from pathlib import Path

import mlflow
import pytest

from pedpnp.report import curves


def log_run(client, exp_id: str, variant: str, reduction: str, values: list[float]) -> str:
    run = client.create_run(exp_id, tags={"experiment": variant})
    rid = run.info.run_id
    client.log_param(rid, "loss.reduction", reduction)
    for i, v in enumerate(values):
        step = 80 * (i + 1)
        client.log_metric(rid, "val/scene_avg_map", v, step=step)
        client.log_metric(rid, "val/agg_avg_map", v / 2, step=step)
        client.log_metric(rid, "val/motion_nll", 5.0 - i, step=step)
    client.set_terminated(rid)
    return rid


def test_curves_read_every_variant_and_write_csv_and_png(tmp_path: Path) -> None:
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    client = mlflow.MlflowClient(tracking_uri=uri)
    exp = client.create_experiment("curves", artifact_location=str(tmp_path / "art"))
    log_run(client, exp, "fcn", "mean", [0.1, 0.2])
    rid = log_run(client, exp, "sagnn", "mean", [0.15, 0.3, 0.35])
    log_run(client, exp, "sagnn", "sum", [0.05, 0.1, 0.12])
    got = curves.histories(uri, "curves")
    assert set(got) == {"fcn", "sagnn", "sagnn (loss sum)"}
    assert got["sagnn"]["run_id"] == rid
    assert got["sagnn"]["val/scene_avg_map"] == [(80, 0.15), (160, 0.3), (240, 0.35)]
    assert got["fcn"]["val/scene_ace"] == []  # not logged: an empty line, not an error
    paths = curves.write(got, tmp_path / "out", title="test")
    assert all(p.is_file() and p.stat().st_size > 0 for p in paths)
    with (tmp_path / "out" / "curves.csv").open() as f:
        rows = list(csv.DictReader(f))
    sagnn = [r for r in rows if r["variant"] == "sagnn" and r["key"] == "val/agg_avg_map"]
    assert [(int(r["step"]), float(r["value"])) for r in sagnn] == [
        (80, pytest.approx(0.075)), (160, pytest.approx(0.15)), (240, pytest.approx(0.175))
    ]  # fmt: skip


def test_missing_experiment_is_one_clear_error(tmp_path: Path) -> None:
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    mlflow.MlflowClient(tracking_uri=uri).search_experiments()  # the store exists
    with pytest.raises(curves.ReportError, match="no experiment 'nope'"):
        curves.histories(uri, "nope")


def test_a_mistyped_store_is_refused_not_created(tmp_path: Path) -> None:
    uri = f"sqlite:///{tmp_path}/mlfow.db"
    with pytest.raises(curves.ReportError, match=r"no MLflow store at .*mlfow\.db"):
        curves.histories(uri, "curves")
    assert not (tmp_path / "mlfow.db").exists()
