"""pedpnp.runs.sweep: a failing sweep job is recorded and the sweep goes on, on a toy Hydra app
(seconds, no training); tests/integration/test_sweep_failures.py does the same with
``python -m pedpnp.train``."""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import mlflow
import pytest
from hydra.errors import InstantiationException

from pedpnp.runs.sweep import (
    ERROR_TAG,
    EXIT_TAG,
    JOB_RECORD,
    SIGTERM_STATUS,
    error_line,
    exit_status,
    summary,
)
from pedpnp.training.callbacks import SIGTERM_EXIT

#: x=1: a mapped failure (sys.exit(3) while handling the error, as the CLI exits); x=2: an
#: unmapped one (status 1); x=143: stopped by SIGTERM; x=130, 131: Ctrl-C; any other x: a result.
APP = """
import sys

import hydra

from pedpnp.runs.sweep import sweep_job


def task(cfg):
    if cfg.x == 1:
        try:
            raise ValueError("loss is nan")
        except ValueError:
            sys.exit(3)
    if cfg.x == 2:
        raise RuntimeError("boom\\n  second line")
    if cfg.x == 143:
        sys.exit(143)
    if cfg.x == 130:
        raise KeyboardInterrupt
    if cfg.x == 131:  # Ctrl-C in trainer.fit: Lightning shuts down and exits 1
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt:
            sys.exit(1)
    return float(cfg.x)


main = hydra.main(version_base="1.3", config_path=".", config_name="toy")(
    task if "--no-guard" in sys.argv else sweep_job(task)
)

if __name__ == "__main__":
    sys.argv = [a for a in sys.argv if a != "--no-guard"]
    main()
"""

CONFIG = """
x: 0
experiment_name: toy
logger:
  tracking_uri: sqlite:///{root}/mlflow.db
  experiment_name: toy
hydra:
  sweep:
    dir: {root}/multirun
    subdir: ${{hydra.job.num}}
  callbacks:
    mlflow_sweep:
      _target_: pedpnp.runs.sweep.MlflowSweepCallback
"""


@pytest.fixture(scope="module")
def empty_store(tmp_path_factory) -> Path:
    """An MLflow SQLite store holding the experiment, made once (creating one takes seconds)."""
    path = tmp_path_factory.mktemp("store") / "mlflow.db"
    mlflow.MlflowClient(tracking_uri=f"sqlite:///{path}").create_experiment("toy")
    return path


def _toy_sweep(root: Path, store: Path, *args: str) -> subprocess.CompletedProcess:
    shutil.copyfile(store, root / "mlflow.db")
    (root / "app.py").write_text(textwrap.dedent(APP))
    (root / "toy.yaml").write_text(CONFIG.format(root=root))
    return subprocess.run(
        [sys.executable, str(root / "app.py"), "-m", *args],
        cwd=root,
        capture_output=True,
        text=True,
        timeout=120,
    )


def _runs(root: Path) -> tuple[mlflow.entities.Run, list[mlflow.entities.Run]]:
    client = mlflow.MlflowClient(tracking_uri=f"sqlite:///{root}/mlflow.db")
    runs = client.search_runs([client.get_experiment_by_name("toy").experiment_id])
    (parent,) = [r for r in runs if r.data.tags.get("kind") == "sweep-parent"]
    children = [r for r in runs if r.data.tags.get("mlflow.parentRunId") == parent.info.run_id]
    assert len(runs) == 1 + len(children)
    return parent, children


def _records(root: Path) -> dict[int, dict]:
    return {
        int(p.parent.name): json.loads(p.read_text())
        for p in (root / "multirun").glob(f"*/{JOB_RECORD}")
    }


def test_failing_jobs_are_recorded_and_the_sweep_goes_on(tmp_path, empty_store):
    proc = _toy_sweep(tmp_path, empty_store, "x=0,1,2,3")
    assert proc.returncode == 3, proc.stderr[-3000:]  # the first failure's (job #1) status
    assert (
        proc.stderr.strip().splitlines()[-1]
        == "2 of 4 jobs failed: #1 x=1 (exit 3); #2 x=2 (exit 1)"
    )
    records = _records(tmp_path)
    assert sorted(records) == [0, 1, 2, 3]  # every job ran
    assert [records[i]["status"] for i in range(4)] == ["FINISHED", "FAILED", "FAILED", "FINISHED"]
    assert records[3]["value"] == 3.0 and records[3]["exit_code"] == 0
    parent, children = _runs(tmp_path)
    assert parent.info.status == "FAILED"
    assert parent.data.metrics == {"sweep.jobs": 4, "sweep.failed": 2, "sweep.finished": 2}
    assert parent.data.tags["sweep.failed"] == "2" and parent.data.tags["sweep.jobs"] == "4"
    # the toy opens no MLflow run of its own: each failed job gets a FAILED child run
    tags = sorted((c.data.tags[EXIT_TAG], c.data.tags[ERROR_TAG]) for c in children)
    assert tags == [("1", "RuntimeError: boom second line"), ("3", "ValueError: loss is nan")]
    assert {c.info.status for c in children} == {"FAILED"}
    assert {records[1]["run_id"], records[2]["run_id"]} == {c.info.run_id for c in children}


@pytest.mark.parametrize(
    ("stop", "returncode", "status"),
    # SIGTERM, Ctrl-C, Ctrl-C as Lightning reports it
    [(143, SIGTERM_STATUS, "FAILED"), (130, -signal.SIGINT, "KILLED"), (131, 1, "KILLED")],
)
def test_sigterm_and_ctrl_c_stop_the_sweep_and_end_the_parent(
    tmp_path, empty_store, stop, returncode, status
):
    proc = _toy_sweep(tmp_path, empty_store, f"x=0,{stop},2")
    assert proc.returncode == returncode, proc.stderr[-3000:]
    assert sorted(_records(tmp_path)) == [0, 1][: 2 if stop == 143 else 1]  # #2 never started
    assert "sweep stopped before its end; so far " in proc.stderr
    parent, _ = _runs(tmp_path)
    assert parent.info.status == status  # not left RUNNING


def test_without_the_guard_exceptions_are_still_recorded_and_the_parent_ended(
    tmp_path, empty_store
):
    """A task function without sweep_job: Hydra's basic sweeper raises after the jobs ran; the
    callback's on_job_end has recorded them and the parent is ended at exit."""
    proc = _toy_sweep(tmp_path, empty_store, "x=0,2,3", "--no-guard")
    assert proc.returncode == 1
    assert [r["status"] for _, r in sorted(_records(tmp_path).items())] == [
        "FINISHED",
        "FAILED",
        "FINISHED",
    ]
    parent, (child,) = _runs(tmp_path)
    assert parent.info.status == "FAILED" and parent.data.metrics["sweep.failed"] == 1
    assert child.data.tags[EXIT_TAG] == "1" and child.info.status == "FAILED"


def test_error_line_and_exit_status():
    assert SIGTERM_STATUS == SIGTERM_EXIT
    assert [exit_status(c) for c in (None, 0, 3, "message")] == [0, 0, 3, 1]
    try:
        try:
            raise KeyError("k")
        except KeyError:
            sys.exit(4)
    except SystemExit as err:
        assert error_line(err) == "KeyError: 'k'"
    assert error_line(SystemExit(2)) == "SystemExit: exit status 2"
    try:
        raise InstantiationException("Error in call") from ValueError("bad\nvalue")
    except InstantiationException as err:
        assert error_line(err) == "ValueError: bad value"
    assert len(error_line(RuntimeError("x" * 5000))) == 1000


@pytest.mark.parametrize(
    ("statuses", "expected"),
    [
        ([0, 0], ("2 of 2 jobs finished", 0)),
        ([0, 4, 2], ("2 of 3 jobs failed: #1 b=1 (exit 4); #2 b=2 (exit 2)", 4)),
    ],
)
def test_summary_names_the_failed_jobs_by_their_own_overrides(statuses, expected):
    records = [
        {
            "job": i,
            "overrides": ["a=1", "~c=null", f"b={i}"],
            "status": "FAILED" if s else "FINISHED",
        }
        | {"exit_code": s}
        for i, s in enumerate(statuses)
    ]
    assert summary(records, common=["a=1", "~c", "b=0,1,2"]) == expected


def test_without_mlflow_the_summary_and_exit_status_still_come(tmp_path, empty_store):
    """``~logger`` (as ``logger=csv``): no parent run, no runs at all; records, line, status."""
    proc = _toy_sweep(tmp_path, empty_store, "x=0,1", "~logger")
    assert proc.returncode == 3, proc.stderr[-3000:]
    assert proc.stderr.strip().splitlines()[-1] == "1 of 2 jobs failed: #1 x=1 (exit 3)"
    assert [r["status"] for _, r in sorted(_records(tmp_path).items())] == ["FINISHED", "FAILED"]
    client = mlflow.MlflowClient(tracking_uri=f"sqlite:///{tmp_path}/mlflow.db")
    assert client.search_runs([client.get_experiment_by_name("toy").experiment_id]) == []


def test_summary_of_a_one_job_sweep_names_all_its_overrides():
    record = {"job": 0, "overrides": ["a=1", "b=2"], "status": "FAILED", "exit_code": 4}
    assert summary([record], common=[]) == ("1 of 1 jobs failed: #0 a=1 b=2 (exit 4)", 4)
