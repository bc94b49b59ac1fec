"""A failing sweep job is recorded and the sweep goes on (docs/reliability.md, "Sweeps"):
``python -m pedpnp.train -m`` at ``scale=smoke`` with one bad point."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import mlflow
from tests.helpers.runs import run_env

from pedpnp.runs.sweep import ERROR_TAG, EXIT_TAG, JOB_RECORD

#: One optimiser step per epoch would not reach the NaN check of the diverged step: two.
SHORT = (
    "scale=smoke",
    "trainer.max_epochs=1",
    "+trainer.limit_train_batches=2",
    "+trainer.limit_val_batches=1",
    "+trainer.limit_test_batches=1",
)


def _train(root: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "pedpnp.train", "-m", *args, f"hydra.sweep.dir={root}/multirun"],
        cwd=root,
        env=run_env(root),
        capture_output=True,
        text=True,
        timeout=400,
    )


def test_a_failing_job_is_recorded_and_the_sweep_goes_on(tmp_path):
    """The middle job's learning rate diverges at its first step (exit status 3 as a single
    run): all three jobs run, the sweep exits 3 with one summary line."""
    proc = _train(tmp_path, *SHORT, "optim.lr=1e-3,1e30,2e-3")
    assert proc.returncode == 3, proc.stderr[-4000:]
    assert proc.stderr.strip().splitlines()[-1] == "1 of 3 jobs failed: #1 optim.lr=1e+30 (exit 3)"
    jobs = tmp_path / "multirun"
    records = [json.loads((jobs / str(i) / JOB_RECORD).read_text()) for i in range(3)]
    assert [r["status"] for r in records] == ["FINISHED", "FAILED", "FINISHED"]
    assert (jobs / "0" / "metrics.json").is_file() and (jobs / "2" / "metrics.json").is_file()
    assert not (jobs / "1" / "metrics.json").exists()

    client = mlflow.MlflowClient(tracking_uri=f"sqlite:///{tmp_path}/mlflow.db")
    runs = client.search_runs([client.get_experiment_by_name("pedpnp").experiment_id])
    (parent,) = [r for r in runs if r.data.tags.get("kind") == "sweep-parent"]
    children = {
        r.data.params["optim.lr"]: r
        for r in runs
        if r.data.tags.get("mlflow.parentRunId") == parent.info.run_id
    }
    assert len(runs) == 4 and sorted(children) == ["0.001", "0.002", "1e+30"]
    assert parent.info.status == "FAILED"
    assert parent.data.metrics == {"sweep.jobs": 3, "sweep.failed": 1, "sweep.finished": 2}
    assert (parent.data.tags["sweep.jobs"], parent.data.tags["sweep.failed"]) == ("3", "1")
    failed = children["1e+30"]
    assert failed.info.status == "FAILED" and failed.info.run_id == records[1]["run_id"]
    assert failed.data.tags[EXIT_TAG] == "3"
    error = failed.data.tags[ERROR_TAG]
    assert error.startswith("NonFiniteLossError: non-finite output: ") and "\n" not in error
    for lr in ("0.001", "0.002"):
        ok = children[lr]
        assert ok.info.status == "FINISHED" and "test/scene_avg_map" in ok.data.metrics
        assert ERROR_TAG not in ok.data.tags


def test_a_bad_key_is_refused_before_the_sweep_starts(tmp_path):
    """A config error in the multirun's own composition: exit 2 and one line, before any parent
    run or job folder exists; a swept key that does not exist likewise."""
    for args in (("optim.lrr=1e-3", "seed=0,1"), ("optim.lrr=1e-3,2e-3",)):
        proc = _train(tmp_path, "scale=smoke", *args)
        assert proc.returncode == 2, proc.stderr[-4000:]
        (line,) = proc.stderr.strip().splitlines()
        assert (
            line.startswith("config error: optim.lrr = 1e-3") and "did you mean optim.lr?" in line
        )
        assert not (tmp_path / "multirun").exists() and not (tmp_path / "mlflow.db").exists()
