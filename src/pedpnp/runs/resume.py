"""``resume=true``: find the run of the same config and its output folder.

A run is found by the hash of its resolved config (:func:`config_hash`), recorded in the output
folder (:data:`RUN_RECORD`) and as an MLflow tag (:data:`CONFIG_HASH_TAG`).
"""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from pedpnp.core.io import stable_hash

#: Tags that let ``resume=true`` find a run: the resolved config's hash and the run's output folder.
CONFIG_HASH_TAG = "pedpnp.config_hash"
OUT_DIR_TAG = "pedpnp.out_dir"
#: Written into the output folder at the start of every run (resume without MLflow).
RUN_RECORD = "pedpnp_run.json"
#: Keys left out of the config hash: they say how to run (and where), not what is trained; a
#: dotted key drops one key of a block.
NOT_HASHED = ("resume", "hydra", "paths", "callbacks", "logger.fallback_dir")


def config_hash(cfg: DictConfig) -> str:
    """Short sha256 of the resolved config without ``resume`` and Hydra's own keys: the same
    command line (plus ``resume=true``) gives the same hash."""
    container = OmegaConf.to_container(cfg, resolve=True)
    for key in NOT_HASHED:
        node, *rest = key.split(".", 1)
        if rest and isinstance(container.get(node), dict):
            container[node].pop(rest[0], None)
        elif not rest:
            container.pop(key, None)
    return stable_hash(container, length=16)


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
