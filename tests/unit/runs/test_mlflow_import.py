"""The offline MLflow log and its import (``pedpnp-mlflow-import``), in-process on Lightning's
BoringModel: the import uploads the checkpoints and artifacts, tolerates a truncated last line,
is idempotent, and gives the run folder's record the run id."""

from __future__ import annotations

import json
import logging
import subprocess
import sys
from pathlib import Path

import lightning as L
import mlflow
import pytest
import torch
from lightning.pytorch.callbacks import ModelCheckpoint
from lightning.pytorch.demos.boring_classes import BoringModel

from pedpnp.cli.mlflow_import import main as import_main
from pedpnp.runs.logger import (
    OFFLINE_LOG,
    OFFLINE_LOG_TAG,
    ResilientMLFlowLogger,
    import_offline_log,
    read_offline_log,
)
from pedpnp.runs.resume import CONFIG_HASH_TAG, RUN_LOCK, read_record, write_record

HASH = "cafe0123"


class Logged(BoringModel):
    def training_step(self, batch, batch_idx):
        out = super().training_step(batch, batch_idx)
        self.log("train/loss", out["loss"])
        return out


def _offline_run(root: Path, epochs: int = 2, finish: bool = True) -> tuple[Path, str]:
    """A fit whose store is down from the start (its folder is a file); returns the run folder
    and the URI that works once the store is back."""
    blocker = root / "ml"
    blocker.write_text("")
    uri = f"sqlite:///{blocker}/mlflow.db"
    out = root / "run"
    write_record(out, {"config_hash": HASH, "run_id": None, "status": "running"})
    logger = ResilientMLFlowLogger(
        experiment_name="pedpnp", tracking_uri=uri, fallback_dir=str(out),
        artifact_location=str(root / "ml" / "mlartifacts"), log_model=True,
        tags={CONFIG_HASH_TAG: HASH},
    )  # fmt: skip
    assert logger.offline
    logger.log_hyperparams({"seed": 0, "lr": 0.1})
    cfg_file = out / "config.yaml"
    cfg_file.write_text("seed: 0\n")
    logger.experiment.log_artifact(logger.run_id, str(cfg_file))
    trainer = L.Trainer(
        max_epochs=epochs, limit_train_batches=3, limit_val_batches=1, logger=logger,
        log_every_n_steps=1, enable_progress_bar=False, enable_model_summary=False,
        callbacks=[ModelCheckpoint(dirpath=out / "checkpoints", save_last=True)],
    )  # fmt: skip
    trainer.fit(Logged())
    if not finish:  # as after a SIGKILL: no status after the last process's 'run' entry
        lines = (out / OFFLINE_LOG).read_text().splitlines()
        kept = [x for x in lines if '"kind": "status"' not in x and '"kind": "artifact' not in x]
        (out / OFFLINE_LOG).write_text("\n".join(kept) + "\n")
    blocker.unlink()  # MLflow is back
    blocker.mkdir()
    return out, uri


def _rows(client: mlflow.MlflowClient, run_id: str) -> dict[str, int]:
    run = client.get_run(run_id)
    return {k: len(client.get_metric_history(run_id, k)) for k in run.data.metrics}


def _files(client: mlflow.MlflowClient, run_id: str, path: str | None = None) -> list[str]:
    out = []
    for a in client.list_artifacts(run_id, path):
        out += _files(client, run_id, a.path) if a.is_dir else [a.path]
    return out


def test_import_uploads_checkpoints_and_artifacts_and_is_idempotent(tmp_path, monkeypatch):
    out, uri = _offline_run(tmp_path)
    (tmp_path / "elsewhere").mkdir()
    monkeypatch.chdir(tmp_path / "elsewhere")
    done = import_offline_log(out)
    client = mlflow.MlflowClient(tracking_uri=uri)
    run = client.get_run(done.run_id)
    assert done.created and run.info.status == "FINISHED" and done.status == "FINISHED"
    assert run.data.params == {"seed": "0", "lr": "0.1"}
    assert run.data.tags[OFFLINE_LOG_TAG] and run.data.tags[CONFIG_HASH_TAG] == HASH
    rows = _rows(client, done.run_id)
    assert rows["train/loss"] == 6  # 2 epochs x 3 steps
    files = _files(client, done.run_id)
    assert "config.yaml" in files
    assert "last/last.ckpt" in files and "last/metadata.yaml" in files  # as MLflow gets online
    best = [f for f in files if f.endswith(".ckpt") and not f.startswith("last/")]
    assert len(best) == 1, files
    # the uploaded checkpoint is the run's own, in the experiment's artifact folder
    got = mlflow.artifacts.download_artifacts(
        run_id=done.run_id, artifact_path="last/last.ckpt", dst_path=str(tmp_path / "dl"),
        tracking_uri=uri,
    )  # fmt: skip
    assert Path(got).read_bytes() == (out / "checkpoints" / "last.ckpt").read_bytes()
    assert torch.load(got, weights_only=True)["global_step"] == 6
    assert list((tmp_path / "ml" / "mlartifacts").rglob("last.ckpt"))
    assert not (tmp_path / "elsewhere" / "mlruns").exists()  # not MLflow's ./mlruns default
    # the folder's record now names the run: resume=true continues it in MLflow
    assert read_record(out)["run_id"] == done.run_id

    again = import_offline_log(out)  # idempotent: the same run, nothing added
    assert again.run_id == done.run_id and not again.created
    assert again.metrics == 0 and again.metrics_present == done.metrics and again.params == 0
    assert _rows(client, done.run_id) == rows
    assert len(client.search_runs([run.info.experiment_id])) == 1
    assert sorted(_files(client, done.run_id)) == sorted(files)


def test_a_truncated_last_line_is_skipped_with_a_warning(tmp_path, caplog, capsys):
    out, uri = _offline_run(tmp_path)
    log = out / OFFLINE_LOG
    text = log.read_text()
    log.write_text(text + '{"kind": "metric", "key": "train/loss", "val')  # killed mid-write
    n_lines = len(text.splitlines()) + 1
    with caplog.at_level(logging.WARNING, logger="pedpnp.runs.logger"):
        entries, skipped = read_offline_log(log)
    assert skipped == [n_lines] and len(entries) == n_lines - 1
    assert any(f"{OFFLINE_LOG}:{n_lines}: truncated last line" in r.message for r in caplog.records)
    assert import_main([str(out)]) == 0  # the command: imports the rest
    printed = capsys.readouterr().out
    run_id = read_record(out)["run_id"]
    assert run_id in printed
    client = mlflow.MlflowClient(tracking_uri=uri)
    assert _rows(client, run_id)["train/loss"] == 6
    assert client.get_run(run_id).info.status == "FINISHED"


def test_a_resumed_writer_starts_a_new_line_after_a_torn_one(tmp_path):
    """A run killed while writing a line, then resumed offline: its first entry must not be
    glued onto the torn line (that would lose the resumed process's 'run' entry)."""
    out = tmp_path / "run"
    out.mkdir()
    (out / OFFLINE_LOG).write_text('{"kind": "run", "run_id": null}\n{"kind": "met')
    blocker = tmp_path / "ml"
    blocker.write_text("")
    logger = ResilientMLFlowLogger(
        experiment_name="pedpnp", tracking_uri=f"sqlite:///{blocker}/mlflow.db",
        fallback_dir=str(out),
    )  # fmt: skip
    logger.log_metrics({"m": 1.0}, step=3)
    entries, skipped = read_offline_log(out / OFFLINE_LOG)
    assert skipped == [2]
    assert [e["kind"] for e in entries] == ["run", "run", "metric"]


def test_a_killed_run_is_imported_killed_and_a_live_one_stays_running(tmp_path):
    out, uri = _offline_run(tmp_path, finish=False)
    lock = out / RUN_LOCK
    holder = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        lock.write_text(json.dumps({"pid": holder.pid}))  # still training
        live = import_offline_log(out)
        client = mlflow.MlflowClient(tracking_uri=uri)
        assert live.status is None and client.get_run(live.run_id).info.status == "RUNNING"
    finally:
        holder.kill()
        holder.wait()
    dead = import_offline_log(out)  # the process is gone: it was killed
    assert dead.run_id == live.run_id and dead.metrics == 0
    assert client.get_run(dead.run_id).info.status == "KILLED"


def test_the_command_refuses_a_missing_log_and_a_broken_store(tmp_path, capsys):
    with pytest.raises(SystemExit) as err:
        import_main([str(tmp_path / "nowhere")])
    assert err.value.code == 2
    assert "pedpnp-mlflow-import: error:" in capsys.readouterr().err
    out, _ = _offline_run(tmp_path)
    broken = tmp_path / "broken.db"
    broken.write_bytes(b"this is not a database" * 100)
    with pytest.raises(SystemExit) as err:
        import_main([str(out), "--tracking-uri", f"sqlite:///{broken}"])
    assert err.value.code == 1
    message = capsys.readouterr().err
    assert "pedpnp-mlflow-import: error: MLflow" in message and "Traceback" not in message


def test_long_params_are_shortened_saying_so_and_where_the_whole_value_is() -> None:
    from pedpnp.runs.logger import LONG_PARAM_SUFFIX, PARAM_CHARS, param_values

    long_value = ["x" * 20] * 30  # its str is 690 characters
    out, long = param_values({"a": 1, "b": long_value, "c": "y" * PARAM_CHARS})
    assert long == ["b"]
    assert out["a"] == 1 and out["c"] == "y" * PARAM_CHARS  # at the limit: kept as it is
    assert len(out["b"]) == PARAM_CHARS and out["b"].endswith(LONG_PARAM_SUFFIX)
    assert str(long_value).startswith(out["b"][: -len(LONG_PARAM_SUFFIX)])
