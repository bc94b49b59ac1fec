"""Opening a new MLflow store from several processes at once (p01): the SQLite migration and the
experiment's creation are serialised by ``<db>.lock``, so no first run goes offline."""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import mlflow
import pytest

from pedpnp.core.mlflow_store import sqlite_path, store_lock


@pytest.mark.parametrize(
    ("uri", "path"),
    [
        ("sqlite:////abs/mlflow.db", "/abs/mlflow.db"),
        ("sqlite:///rel/mlflow.db", "rel/mlflow.db"),
        ("sqlite:///mlflow.db?timeout=30", "mlflow.db"),
        ("sqlite:///:memory:", None),
        ("http://localhost:5000", None),
        ("file:./mlruns", None),
        ("", None),
        (None, None),
    ],
)
def test_sqlite_path_names_the_database_file_of_sqlite_uris_only(uri, path):
    assert sqlite_path(uri) == (None if path is None else Path(path))


def test_the_lock_waits_for_its_holder_then_goes_on_with_a_warning(tmp_path, caplog):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    entered = []

    def second() -> None:
        t0 = time.monotonic()
        with store_lock(uri, timeout_s=0.3):
            entered.append(time.monotonic() - t0)

    with store_lock(uri):
        thread = threading.Thread(target=second)
        with caplog.at_level(logging.WARNING, logger="pedpnp.core.mlflow_store"):
            thread.start()
            thread.join()
    assert entered and entered[0] >= 0.3  # it waited for the holder (another open file)
    assert "held by another process" in caplog.text
    t0 = time.monotonic()
    with store_lock(uri, timeout_s=5):  # released: taken at once
        pass
    assert time.monotonic() - t0 < 0.5
    assert (tmp_path / "mlflow.db.lock").is_file()


def test_a_folder_that_cannot_hold_the_lock_leaves_the_call_unlocked(tmp_path):
    with store_lock(f"sqlite:///{tmp_path}/missing/mlflow.db"):
        pass  # no exception: the store's own error is what the caller reports


_FIRST_RUN = """
import json, sys, time
from pedpnp.runs.logger import ResilientMLFlowLogger
uri, folder, start = sys.argv[1], sys.argv[2], float(sys.argv[3])
while time.time() < start:
    time.sleep(0.001)
logger = ResilientMLFlowLogger(experiment_name="pedpnp", tracking_uri=uri, fallback_dir=folder)
run_id = logger.run_id
logger.log_metrics({"m": 1.0}, step=0)
logger.finalize("success")
print(json.dumps({"offline": logger.offline, "run_id": run_id}))
"""


@pytest.mark.slow  # about 20 s: three processes import Lightning and MLflow
def test_three_first_runs_at_once_on_a_new_store_all_reach_it(tmp_path):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    start = time.time() + 8.0  # all three have imported by then; they open the store together
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", _FIRST_RUN, uri, str(tmp_path / f"run{i}"), str(start)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )
        for i in range(3)
    ]
    results = []
    for proc in procs:
        out, err = proc.communicate(timeout=180)
        assert proc.returncode == 0, err[-2000:]
        assert "MLflow unreachable" not in err, err[-2000:]
        results.append(json.loads(out.strip().splitlines()[-1]))
    assert [r["offline"] for r in results] == [False] * 3
    client = mlflow.MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name("pedpnp")
    runs = client.search_runs([exp.experiment_id])
    assert sorted(r.info.run_id for r in runs) == sorted(r["run_id"] for r in results)
    assert {r.info.status for r in runs} == {"FINISHED"}
    assert len(client.search_experiments()) == 2  # Default and pedpnp, created once
