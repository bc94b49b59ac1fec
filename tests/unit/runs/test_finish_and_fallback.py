"""The MLflow run ends FINISHED only when ``pedpnp.train`` says so (k04), ``resume=true`` falls
back from an unreadable ``last.ckpt`` (r03), and ``evaluate`` keeps its files when MLflow cannot
take them (e09)."""

from __future__ import annotations

import json
import logging
import os
import sqlite3
from pathlib import Path

import mlflow
import pytest
import torch
from omegaconf import OmegaConf

from pedpnp.cli.evaluate import log_or_warn
from pedpnp.runs.logger import ResilientMLFlowLogger
from pedpnp.training.checkpoint import pick_resume_checkpoint, resume_candidates


def _status(uri: str, run_id: str) -> str:
    return mlflow.MlflowClient(tracking_uri=uri).get_run(run_id).info.status


def _held(tmp_path: Path) -> tuple[str, ResilientMLFlowLogger]:
    """``(uri, logger)``: an online logger with its finish held and one metric logged."""
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    logger = ResilientMLFlowLogger(
        experiment_name="pedpnp", tracking_uri=uri, fallback_dir=str(tmp_path / "out")
    )
    logger.hold_finish()
    logger.log_metrics({"m": 1.0}, step=0)
    return uri, logger


def test_a_held_finish_leaves_the_run_running_until_finish(tmp_path):
    uri, logger = _held(tmp_path)
    logger.finalize("success")  # what Lightning does at the end of fit and of test
    assert _status(uri, logger.run_id) == "RUNNING"
    logger.finish()
    assert _status(uri, logger.run_id) == "FINISHED"


def test_a_held_finish_still_marks_a_failure_at_once(tmp_path):
    uri, logger = _held(tmp_path)
    logger.finalize("failed")
    assert _status(uri, logger.run_id) == "FAILED"


def test_a_held_finish_offline_writes_the_status_only_at_finish(tmp_path):
    logger = ResilientMLFlowLogger(
        experiment_name="pedpnp",
        tracking_uri=f"sqlite:///{tmp_path}/mlflow.db",
        fallback_dir=str(tmp_path / "out"),
        offline=True,
    )
    logger.hold_finish()
    logger.finalize("success")

    def statuses() -> list[str]:
        lines = logger.offline_log.read_text().splitlines()
        return [e["status"] for e in map(json.loads, lines) if e["kind"] == "status"]

    assert statuses() == []
    logger.finish()
    assert statuses() == ["FINISHED"]


def _ckpt(path: Path, step: int, mtime: float) -> Path:
    torch.save({"state_dict": {}, "global_step": step}, path)
    os.utime(path, (mtime, mtime))
    return path


def test_an_unreadable_last_ckpt_falls_back_to_the_newest_readable_checkpoint(tmp_path):
    last = tmp_path / "last.ckpt"
    _ckpt(last, 9, 1000)
    assert pick_resume_checkpoint(last) == (last, None)
    last.write_bytes(last.read_bytes()[:100])  # cut short
    older = _ckpt(tmp_path / "epoch=0-step=4.ckpt", 4, 100)
    newer = _ckpt(tmp_path / "epoch=1-step=8.ckpt", 8, 200)
    broken = _ckpt(tmp_path / "epoch=2-step=9.ckpt", 9, 300)
    broken.write_bytes(b"not a checkpoint")
    _ckpt(tmp_path / "nonfinite-step9.ckpt", 9, 400)  # would give NaN again: never chosen
    (tmp_path / "notes.txt").write_text("x")
    assert resume_candidates(last) == [broken, newer, older]
    chosen, why = pick_resume_checkpoint(last)
    assert chosen == newer and why
    assert last.exists() and broken.exists()  # nothing deleted


def test_no_readable_checkpoint_gives_none_and_the_reason(tmp_path):
    last = tmp_path / "last.ckpt"
    last.write_bytes(b"PK\x03\x04 truncated")
    torch.save([1, 2], tmp_path / "epoch=0-step=4.ckpt")  # loads, but is no checkpoint
    chosen, why = pick_resume_checkpoint(last)
    assert chosen is None and why


def _eval_cfg(tmp_path: Path) -> object:
    return OmegaConf.create(
        {
            "ckpt": str(tmp_path / "model.ckpt"),
            "experiment_name": "pedpnp",
            "logger": {
                "tracking_uri": f"sqlite:///{tmp_path}/mlflow.db",
                "artifact_location": None,
            },
        }
    )


def _check_warns(tmp_path: Path, caplog) -> None:
    out = tmp_path / "eval"
    out.mkdir()
    (out / "metrics.json").write_text("{}")
    with caplog.at_level(logging.WARNING, logger="pedpnp.cli.evaluate"):
        assert log_or_warn(_eval_cfg(tmp_path), None, out, {"a": 1.0}) is None
    said = [r.getMessage() for r in caplog.records if "MLflow unreachable" in r.getMessage()]
    assert len(said) == 1 and str(out) in said[0] and "not logged to MLflow" in said[0]
    assert (out / "metrics.json").read_text() == "{}"


def test_evaluate_with_a_corrupt_store_warns_and_keeps_its_files(tmp_path, caplog):
    (tmp_path / "mlflow.db").write_bytes(b"this is not an SQLite database" * 100)
    _check_warns(tmp_path, caplog)


@pytest.mark.slow  # about 25 s: MLflow waits out SQLite's lock timeout
def test_evaluate_with_a_locked_store_warns_and_keeps_its_files(tmp_path, caplog):
    """The review's e09: a locked store used to end ``evaluate`` with a traceback, exit 1."""
    from pedpnp.runs.sweep import ensure_experiment

    ensure_experiment(f"sqlite:///{tmp_path}/mlflow.db", "pedpnp", None)
    lock = sqlite3.connect(tmp_path / "mlflow.db", isolation_level=None)
    lock.execute("BEGIN EXCLUSIVE")
    try:
        _check_warns(tmp_path, caplog)
    finally:
        lock.close()
