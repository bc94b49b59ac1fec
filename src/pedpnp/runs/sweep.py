"""A parent MLflow run per Hydra multirun, and the experiment it lives in.

A Hydra multirun gets one parent run (created by :class:`MlflowSweepCallback` before any job
starts, which also creates the SQLite database and the experiment once, so parallel jobs never race
to create them); every job's run is tagged ``mlflow.parentRunId`` (:func:`pedpnp.runs.tags.run_tags`)
and nests under it in the UI.
"""

from __future__ import annotations

import logging
import os
from typing import Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf

from pedpnp.runs.tags import PARENT_ENV, git_commit

log = logging.getLogger(__name__)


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
            # MLflow keys cannot hold the override prefixes (+experiment, ++key, ~key)
            client.log_param(run.info.run_id, str(key).lstrip("+~")[:250], str(value)[:6000])
        os.environ[PARENT_ENV] = run.info.run_id
        self._client, self._run_id = client, run.info.run_id
        log.info("MLflow parent run %s for this sweep (experiment %s)", run.info.run_id, name)

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        if getattr(self, "_run_id", None):
            self._client.set_terminated(self._run_id, "FINISHED")
            os.environ.pop(PARENT_ENV, None)
