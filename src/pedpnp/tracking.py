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
from omegaconf import DictConfig, OmegaConf

log = logging.getLogger(__name__)
PARENT_ENV = "PEDPNP_MLFLOW_PARENT_RUN"
REPO = Path(__file__).resolve().parents[2]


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
        "variant": choices.get("model", "?"),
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
        params = OmegaConf.to_container(config.hydra.sweeper.get("params") or {}, resolve=True)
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
