"""MLflow bookkeeping shared by runs and sweeps: the store, run tags, and a parent run per sweep.

A Hydra multirun gets one parent run (created by :class:`MlflowSweepCallback` before any job
starts, which also creates the SQLite database and the experiment once, so parallel jobs never race
to create them); every job's run is tagged ``mlflow.parentRunId`` and nests under it in the UI.
"""

from __future__ import annotations

import logging
import os
import subprocess
from pathlib import Path
from typing import Any

from hydra.experimental.callback import Callback
from lightning.pytorch.loggers import MLFlowLogger
from lightning.pytorch.loggers.logger import rank_zero_experiment
from omegaconf import DictConfig, OmegaConf

from pedpnp.core.paths import REPO_ROOT as REPO

log = logging.getLogger(__name__)
PARENT_ENV = "PEDPNP_MLFLOW_PARENT_RUN"


def git_commit() -> str:
    """The checkout's commit, ``+dirty`` when it has uncommitted changes; ``unknown`` outside git."""
    try:
        sha = subprocess.run(
            ["git", "rev-parse", "--short=12", "HEAD"],
            cwd=REPO,
            capture_output=True,
            text=True,
            check=True,
            timeout=10,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=10,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return sha + ("+dirty" if dirty else "")


def run_tags(cfg: DictConfig) -> dict[str, str]:
    """Tags that make runs comparable at a glance: model, variant, λs, curriculum, seed, scale, data,
    commit, and the parent sweep run when there is one."""
    choices = _choices()
    w = cfg.loss.weights
    tags = {
        "model": choices.get("model", "?"),
        "variant": choices.get("variant") or choices.get("model", "?"),  # +variant=<row>
        "lambdas": f"{w.class_},{w.reg},{w.pred},{w.scene}",
        "curriculum": choices.get("curriculum", "?"),
        "seed": str(cfg.seed),
        "scale": choices.get("scale", "?"),
        "data": choices.get("data", "?"),
        "git_commit": git_commit(),
    }
    if "sweep" in choices:
        tags["sweep"] = str(choices["sweep"])
    parent = os.environ.get(PARENT_ENV)
    if parent:
        tags["mlflow.parentRunId"] = parent
    return tags


def run_name(cfg: DictConfig) -> str:
    """A readable, unique-enough run name: the model and the job's overrides (seeded runs would
    otherwise all get MLflow's same 'random' name)."""
    from hydra.core.hydra_config import HydraConfig

    model = _choices().get("model", "run")
    if not HydraConfig.initialized():
        return str(model)
    overrides = HydraConfig.get().job.override_dirname
    return f"{model} {overrides}".strip()[:250]


def _choices() -> dict[str, Any]:
    from hydra.core.hydra_config import HydraConfig

    if not HydraConfig.initialized():
        return {}
    return dict(HydraConfig.get().runtime.choices)


def ensure_experiment(tracking_uri: str, name: str, artifact_location: str | None) -> str:
    """Create the store and the experiment if missing (idempotent); returns the experiment id."""
    import mlflow

    client = mlflow.MlflowClient(tracking_uri=tracking_uri)
    exp = client.get_experiment_by_name(name)
    if exp is not None:
        return exp.experiment_id
    try:
        return client.create_experiment(name, artifact_location=artifact_location)
    except mlflow.exceptions.MlflowException:  # created meanwhile by another process
        return client.get_experiment_by_name(name).experiment_id


class MlflowSweepCallback(Callback):
    """Hydra callback: a parent MLflow run around a multirun; jobs nest under it."""

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        import mlflow
        from hydra.core.hydra_config import HydraConfig

        HydraConfig.instance().set_config(config)  # not yet set when multirun starts
        logger = OmegaConf.to_container(config.logger, resolve=True)
        uri, name = logger["tracking_uri"], logger["experiment_name"]
        exp_id = ensure_experiment(uri, name, logger.get("artifact_location"))
        client = mlflow.MlflowClient(tracking_uri=uri)
        overrides = list(config.hydra.overrides.task)
        sweep = next((o.split("=", 1)[1] for o in overrides if o.startswith("+sweep=")), None)
        node = config.hydra.sweeper.get("params")  # None when the sweep is all on the command line
        params = OmegaConf.to_container(node, resolve=True) if node else {}
        run = client.create_run(
            exp_id,
            run_name=f"sweep:{sweep or 'multirun'}",
            tags={"sweep": str(sweep), "git_commit": git_commit(), "kind": "sweep-parent"},
        )
        for key, value in {"overrides": " ".join(overrides), **params}.items():
            client.log_param(run.info.run_id, str(key)[:250], str(value)[:6000])
        os.environ[PARENT_ENV] = run.info.run_id
        self._client, self._run_id = client, run.info.run_id
        log.info("MLflow parent run %s for this sweep (experiment %s)", run.info.run_id, name)

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        if getattr(self, "_run_id", None):
            self._client.set_terminated(self._run_id, "FINISHED")
            os.environ.pop(PARENT_ENV, None)


# ----------------------------------------------------------------------------- resume

#: Tags that let ``resume=true`` find a run: the resolved config's hash and the run's output folder.
CONFIG_HASH_TAG = "pedpnp.config_hash"
OUT_DIR_TAG = "pedpnp.out_dir"
#: Written into the output folder at the start of every run (resume without MLflow).
RUN_RECORD = "pedpnp_run.json"
#: Keys left out of the config hash: they say how to run, not what is trained.
NOT_HASHED = ("resume", "hydra")


def config_hash(cfg: DictConfig) -> str:
    """Short sha256 of the resolved config without ``resume`` and Hydra's own keys: the same
    command line (plus ``resume=true``) gives the same hash."""
    import hashlib
    import json

    container = OmegaConf.to_container(cfg, resolve=True)
    for key in NOT_HASHED:
        container.pop(key, None)
    blob = json.dumps(container, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


class ResumeError(RuntimeError):
    """``resume=true`` found nothing to continue; the message says what was searched."""


def find_resume(
    cfg_hash: str, out_dir: Path, tracking_uri: str, experiment_name: str
) -> tuple[str, Path]:
    """``(run_id, out_dir)`` of the newest run of this config: the run recorded in ``out_dir``
    itself (a fixed ``hydra.run.dir``, as DVC uses; needs no MLflow), else the newest MLflow run
    of the experiment tagged with ``cfg_hash``. Raises :class:`ResumeError` when there is none."""
    import json

    record = Path(out_dir) / RUN_RECORD
    if record.is_file():
        info = json.loads(record.read_text())
        if info.get("config_hash") == cfg_hash and info.get("run_id"):
            return str(info["run_id"]), Path(out_dir)
    import mlflow

    try:
        client = mlflow.MlflowClient(tracking_uri=tracking_uri)
        exp = client.get_experiment_by_name(experiment_name)
        runs = (
            client.search_runs(
                [exp.experiment_id],
                filter_string=f"tags.`{CONFIG_HASH_TAG}` = '{cfg_hash}'",
                order_by=["attributes.start_time DESC"],
                max_results=1,
            )
            if exp is not None
            else []
        )
    except Exception as err:  # the store is unreachable
        raise ResumeError(
            f"resume=true: cannot search MLflow at {tracking_uri} ({type(err).__name__}: {err}) "
            f"and {record} does not record this config; rerun with hydra.run.dir=<the run's "
            "output folder> resume=true"
        ) from err
    if not runs:
        raise ResumeError(
            f"resume=true: no run of this config (hash {cfg_hash}) in experiment "
            f"{experiment_name!r} at {tracking_uri} or in {out_dir}; start it without resume=true"
        )
    run = runs[0]
    where = run.data.tags.get(OUT_DIR_TAG)
    if not where:
        raise ResumeError(f"resume=true: run {run.info.run_id} has no {OUT_DIR_TAG} tag")
    return run.info.run_id, Path(where)


# ----------------------------------------------------------------------------- MLflow down

OFFLINE_LOG = "mlflow_offline.jsonl"


class _Client:
    """The MLflow client seen through :class:`ResilientMLFlowLogger`: every call that fails
    switches the logger offline and is written to the offline log instead."""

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
                    except Exception as err:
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
    ``fallback_dir/mlflow_offline.jsonl`` (figures beside it). ``python -m pedpnp.runs.logger import
    <fallback_dir>`` puts them into MLflow later (into the same run when it exists)."""

    def __init__(self, *args: Any, fallback_dir: str | os.PathLike[str], **kwargs: Any) -> None:
        self.fallback_dir = Path(fallback_dir)
        self.offline = False
        try:
            super().__init__(*args, **kwargs)
        except Exception as err:  # MLflow 3 opens the store here (its last statement)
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
            except Exception as err:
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
            "import it later with: python -m pedpnp.runs.logger import %s",
            self._tracking_uri,
            type(err).__name__,
            what,
            str(err).splitlines()[0][:300] if str(err) else "",
            self.offline_log,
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
        except Exception as err:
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


def main(argv: list[str] | None = None) -> None:
    """``python -m pedpnp.runs.logger import <folder> [--tracking-uri URI]``."""
    import argparse

    parser = argparse.ArgumentParser(prog="python -m pedpnp.runs.logger")
    sub = parser.add_subparsers(dest="command", required=True)
    imp = sub.add_parser("import", help="log a run's offline MLflow log into MLflow")
    imp.add_argument("folder", help=f"the run's output folder (holding {OFFLINE_LOG})")
    imp.add_argument("--tracking-uri", default=None, help="default: the URI the run used")
    args = parser.parse_args(argv)
    run_id = import_offline(args.folder, args.tracking_uri)
    print(f"imported {args.folder} into MLflow run {run_id}")


if __name__ == "__main__":
    main()
