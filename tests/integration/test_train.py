"""End to end: `python -m pedpnp.train scale=smoke` leaves one complete MLflow run."""

import math
import subprocess
import sys
import time
from pathlib import Path

import mlflow
import pytest
from tests.helpers.runs import run_env


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, float]:
    root = tmp_path_factory.mktemp("train")
    env = run_env(root)
    t0 = time.perf_counter()
    proc = subprocess.run(
        # a recall point the smoke detector reaches (its max recall is about 8 % after 2 epochs),
        # so the test below sees a real validation threshold, different in each epoch
        [
            sys.executable,
            "-m",
            "pedpnp.train",
            "scale=smoke",
            "trainer.max_epochs=2",
            "metrics.recall_point=0.05",
            "detection.score_threshold=0.0",
        ],
        cwd=root,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    elapsed = time.perf_counter() - t0
    assert proc.returncode == 0, proc.stderr[-4000:]
    return root, elapsed


def test_smoke_training_is_fast(smoke_run):
    _, elapsed = smoke_run
    assert elapsed < 60, f"scale=smoke took {elapsed:.1f} s"


def test_smoke_training_logs_one_complete_mlflow_run(smoke_run):
    root, _ = smoke_run
    client = mlflow.MlflowClient(tracking_uri=f"sqlite:///{root}/mlflow.db")
    exp = client.get_experiment_by_name("pedpnp")
    runs = client.search_runs([exp.experiment_id])
    assert len(runs) == 1
    run = runs[0]
    assert run.info.status == "FINISHED"
    params = run.data.params
    assert params["model._target_"] == "pedpnp.models.heads.sagnn.SAGNNHead"
    assert params["grid.resolution"] == "0.4"
    for key in ("val/det_ap_0.5", "val/scene_avg_map", "val/scene_final_map", "val/motion_nll"):
        assert len(client.get_metric_history(run.info.run_id, key)) == 2, key  # one per epoch
    assert "test/scene_avg_map" in run.data.metrics
    assert 0.0 <= run.data.metrics["test/scene_avg_map"] <= 1.0
    # the test ran the best checkpoint at the recall-point threshold of the validation pass that
    # made it best (ModelCheckpoint keeps the first of equal scores), not at the test split's own
    metrics = run.data.metrics
    history = {
        key: [m.value for m in client.get_metric_history(run.info.run_id, key)]
        for key in ("val/scene_avg_map", "val/det_recall_point_threshold")
    }
    scores = history["val/scene_avg_map"]
    best = max(range(len(scores)), key=lambda e: (scores[e], -e))
    tau = history["val/det_recall_point_threshold"][best]
    if math.isfinite(tau):
        assert metrics["test/op_found"] == 1.0
        assert metrics["test/op_threshold"] == pytest.approx(tau, rel=1e-6)
    else:  # the detector never reached the recall point: every detection >= score_threshold
        assert metrics["test/op_found"] == 0.0
        assert metrics["test/op_threshold"] == pytest.approx(0.0)
    assert metrics["test/op_threshold"] != metrics["test/det_recall_point_threshold"]
    assert "test/op_recall" in metrics and "test/missed_scene_prob" in metrics
    assert len(client.get_metric_history(run.info.run_id, "val/op_threshold")) == 2
    artifacts = {a.path for a in client.list_artifacts(run.info.run_id)}
    assert "config.yaml" in artifacts

    def walk(path=None):
        for f in client.list_artifacts(run.info.run_id, path):
            yield from walk(f.path) if f.is_dir else [f.path]

    ckpts = [p for p in walk() if p.endswith(".ckpt")]
    assert ckpts, artifacts  # Lightning's MLflow logger uploads the checkpoints at the end


@pytest.mark.parametrize("logger", ["logger=csv", "~logger"])
def test_training_without_mlflow(tmp_path: Path, logger: str) -> None:
    """``logger=csv`` (metrics as CSV in the run's folder) and ``~logger`` (none) train, test and
    write the run's outputs; no MLflow store is created."""
    env = run_env(tmp_path)
    args = ["scale=smoke", "trainer.max_epochs=1", logger, f"hydra.run.dir={tmp_path}/run"]
    proc = subprocess.run(
        [sys.executable, "-m", "pedpnp.train", *args],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    run = tmp_path / "run"
    assert (run / "model.ckpt").is_file() and (run / "checkpoints" / "last.ckpt").is_file()
    assert "scene_avg_map" in (run / "metrics.json").read_text()
    assert not (tmp_path / "mlflow.db").exists()
    if logger == "logger=csv":
        assert "val/scene_avg_map" in (run / "csv" / "version_0" / "metrics.csv").read_text()
