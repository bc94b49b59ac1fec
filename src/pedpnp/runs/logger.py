"""Lightning's MLflow logger that keeps training when the store is down, and its offline log.

:class:`ResilientMLFlowLogger` is ``conf/logger/mlflow.yaml``'s ``_target_``; what it could not
send is in ``<run dir>/mlflow_offline.jsonl``, which :func:`import_offline` (the command
``pedpnp-mlflow-import``, :mod:`pedpnp.cli.mlflow_import`) logs into MLflow later.
"""

from __future__ import annotations

import functools
import logging
import os
import sqlite3
from pathlib import Path
from typing import Any

from lightning.pytorch.loggers import MLFlowLogger
from lightning.pytorch.loggers.logger import rank_zero_experiment

from pedpnp.runs.sweep import ensure_experiment

log = logging.getLogger(__name__)
#: The command that imports an offline log (named in the warning when MLflow is down).
IMPORT_COMMAND = "pedpnp-mlflow-import"

OFFLINE_LOG = "mlflow_offline.jsonl"


@functools.cache
def store_errors() -> tuple[type[BaseException], ...]:
    """The exceptions that mean the tracking store is unreachable or locked: MLflow's own, SQLite's
    and SQLAlchemy's, and ``OSError`` (connection, timeout, file system; ``requests``' errors
    derive from it). Anything else (a bad figure, a bad value) is a bug and propagates."""
    from mlflow.exceptions import MlflowException

    errors: list[type[BaseException]] = [MlflowException, sqlite3.Error, OSError]
    try:
        from sqlalchemy.exc import SQLAlchemyError
    except ImportError:  # pragma: no cover - MLflow's SQL store needs it
        pass
    else:
        errors.append(SQLAlchemyError)
    return tuple(errors)


class _Client:
    """The MLflow client seen through :class:`ResilientMLFlowLogger`: every call that fails with a
    store error (:func:`store_errors`) switches the logger offline and is written to the offline
    log instead; other errors propagate."""

    def __init__(self, logger: ResilientMLFlowLogger) -> None:
        self._logger = logger

    def __getattr__(self, name: str) -> Any:
        logger = self._logger

        def call(*args: Any, **kwargs: Any) -> Any:
            if not logger.offline:
                client = logger._mlflow_client
                for attempt in (0, 1):  # one retry: a SQLite lock is often brief
                    try:
                        return getattr(client, name)(*args, **kwargs)
                    except store_errors() as err:
                        if attempt:
                            logger.go_offline(f"MlflowClient.{name}", err)
                        else:
                            import time

                            time.sleep(1.0)
            return logger.offline_call(name, *args, **kwargs)

        return call


class ResilientMLFlowLogger(MLFlowLogger):
    """Lightning's ``MLFlowLogger`` that keeps training when the tracking store is unreachable or
    locked: the failing call is retried once, then the logger goes offline for the rest of the
    run with one warning, and every later metric, param, tag, status and figure goes to
    ``fallback_dir/mlflow_offline.jsonl`` (figures beside it). ``pedpnp-mlflow-import <fallback_dir>``
    puts them into MLflow later (into the same run when it exists)."""

    def __init__(self, *args: Any, fallback_dir: str | os.PathLike[str], **kwargs: Any) -> None:
        self.fallback_dir = Path(fallback_dir)
        self.offline = False
        try:
            super().__init__(*args, **kwargs)
        except store_errors() as err:  # MLflow 3 opens the store here (its last statement)
            self._mlflow_client = None
            self.go_offline("connecting to the store", err)

    @property
    def offline_log(self) -> Path:
        return self.fallback_dir / OFFLINE_LOG

    @property
    @rank_zero_experiment
    def experiment(self) -> Any:
        if not self.offline and not self._initialized:
            try:
                MLFlowLogger.experiment.fget(self)  # opens the store, the experiment, the run
            except store_errors() as err:
                self.go_offline("opening the MLflow run", err)
        return _Client(self)

    @property
    def run_id(self) -> str | None:
        _ = self.experiment
        return self._run_id

    def go_offline(self, what: str, err: BaseException) -> None:
        """Switch to the offline log (once), with one warning saying where and how to import."""
        if self.offline:
            return
        self.offline = True
        log.warning(
            "MLflow unreachable at %s (%s while %s: %s); training continues and logs to %s; "
            "import it later with: %s %s (or python -m pedpnp.cli.mlflow_import %s)",
            self._tracking_uri,
            type(err).__name__,
            what,
            str(err).splitlines()[0][:300] if str(err) else "",
            self.offline_log,
            IMPORT_COMMAND,
            self.fallback_dir,
            self.fallback_dir,
        )
        self._write(
            {
                "kind": "run",
                "run_id": self._run_id,
                "experiment": self._experiment_name,
                "tracking_uri": self._tracking_uri,
                "run_name": self._run_name,
                "tags": {k: str(v) for k, v in (self.tags or {}).items()},
            }
        )

    def _write(self, entry: dict[str, Any]) -> None:
        import json

        self.fallback_dir.mkdir(parents=True, exist_ok=True)
        with open(self.offline_log, "a") as fh:
            fh.write(json.dumps(entry, default=str) + "\n")

    def offline_call(self, name: str, *args: Any, **kwargs: Any) -> Any:
        """What an MLflow client call becomes offline (``None`` for reads)."""
        import time

        if name == "log_batch":
            for m in kwargs.get("metrics") or (args[1] if len(args) > 1 else ()):
                self._write(
                    {"kind": "metric", "key": m.key, "value": m.value, "step": m.step,
                     "timestamp": m.timestamp}
                )  # fmt: skip
            params = kwargs.get("params") or (args[2] if len(args) > 2 else ())
            if params:
                self._write({"kind": "params", "params": {p.key: p.value for p in params}})
        elif name == "log_metric":
            _, key, value, *rest = args
            step = kwargs.get("step", rest[1] if len(rest) > 1 else 0)
            self._write(
                {"kind": "metric", "key": key, "value": value, "step": step or 0,
                 "timestamp": int(time.time() * 1000)}
            )  # fmt: skip
        elif name == "log_param":
            self._write({"kind": "params", "params": {args[1]: str(args[2])}})
        elif name == "set_tag":
            self._write({"kind": "tags", "tags": {args[1]: str(args[2])}})
        elif name == "set_terminated":
            status = args[1] if len(args) > 1 else kwargs.get("status", "FINISHED")
            self._write({"kind": "status", "status": status})
        elif name == "log_artifact":
            where = args[2] if len(args) > 2 else kwargs.get("artifact_path")
            self._write({"kind": "artifact", "path": str(args[1]), "artifact_path": where})
        elif name == "log_figure":
            fig, where = args[1], Path(args[2])
            path = self.fallback_dir / "mlflow_offline" / where
            path.parent.mkdir(parents=True, exist_ok=True)
            fig.savefig(path)
            self._write({"kind": "artifact", "path": str(path), "artifact_path": str(where.parent)})
        return None

    def log_missing_metrics(self, metrics: dict[str, float], step: int) -> dict[str, float]:
        """Log those of ``metrics`` that the run holds no value for at ``step``; returns them.
        A resumed run fills in the step that was checkpointed before Lightning logged it (see
        :class:`pedpnp.training.callbacks.ResumeCheckpoint`); offline, every one is written."""
        missing = {}
        for key, value in metrics.items():
            history = self.experiment.get_metric_history(self.run_id, key) or ()
            if not any(m.step == step for m in history):
                missing[key] = value
        if missing:
            self.log_metrics(missing, step)
        return missing

    def finalize(self, status: str = "success") -> None:
        if self.offline:
            mapped = {"success": "FINISHED", "finished": "FINISHED", "failed": "FAILED"}
            self._write({"kind": "status", "status": mapped.get(status, status)})
            return
        try:
            super().finalize(status)
        except store_errors() as err:
            self.go_offline("finishing the run", err)
            self.finalize(status)


def import_offline(folder: str | os.PathLike[str], tracking_uri: str | None = None) -> str:
    """Log ``folder/mlflow_offline.jsonl`` into MLflow: into its run when that run exists in the
    store, else into a new run of its experiment. Returns the run id."""
    import json

    import mlflow
    from mlflow.entities import Metric, Param, RunTag

    path = Path(folder)
    path = path / OFFLINE_LOG if path.is_dir() else path
    entries = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    head = next((e for e in entries if e["kind"] == "run"), None)
    if head is None:
        raise ValueError(f"{path}: no 'run' entry; not a pedpnp offline MLflow log")
    uri = tracking_uri or head["tracking_uri"]
    client = mlflow.MlflowClient(tracking_uri=uri)
    run_id = head.get("run_id")
    try:
        run_id = client.get_run(run_id).info.run_id if run_id else None
    except mlflow.exceptions.MlflowException:
        run_id = None
    if run_id is None:
        exp_id = ensure_experiment(uri, head["experiment"], None)
        tags = dict(head.get("tags") or {})
        if head.get("run_name"):
            tags["mlflow.runName"] = head["run_name"]
        run_id = client.create_run(exp_id, tags=tags).info.run_id
    metrics = [
        Metric(e["key"], float(e["value"]), int(e["timestamp"]), int(e["step"]))
        for e in entries
        if e["kind"] == "metric"
    ]
    for i in range(0, len(metrics), 1000):
        client.log_batch(run_id, metrics=metrics[i : i + 1000])
    params: dict[str, str] = {}
    tags_out: dict[str, str] = {}
    for e in entries:
        params.update(e.get("params", {}) if e["kind"] == "params" else {})
        tags_out.update(e.get("tags", {}) if e["kind"] == "tags" else {})
    existing = client.get_run(run_id).data.params
    plist = [Param(k, str(v)[:6000]) for k, v in params.items() if k not in existing]
    for i in range(0, len(plist), 100):
        client.log_batch(run_id, params=plist[i : i + 100])
    if tags_out:
        client.log_batch(run_id, tags=[RunTag(k, v) for k, v in tags_out.items()])
    for e in entries:
        if e["kind"] == "artifact" and Path(e["path"]).exists():
            client.log_artifact(run_id, e["path"], e.get("artifact_path") or None)
    status = [e["status"] for e in entries if e["kind"] == "status"]
    if status:
        client.set_terminated(run_id, status[-1])
    return run_id
