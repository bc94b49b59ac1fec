"""``python -m pedpnp.train``: compose the config, fit, validate, test, return the optimised metric.

Hydra composes ``conf/config.yaml`` with the groups ``data model backbone loss curriculum trainer
logger scale``; any key can be overridden on the command line, and ``-m`` runs a multirun sweep.
The return value is the best validation value of ``optimized_metric`` (for sweepers).

Reliability (README, "Failure and recovery"): ``resume=true`` continues the newest run of the
same config (:func:`pedpnp.runs.logger.config_hash`) from its ``checkpoints/last.ckpt`` in the same
MLflow run, with the same data order and per-step random draws (:mod:`pedpnp.training.callbacks`), so
on CPU it ends with the metrics of an uninterrupted run. ``last.ckpt`` is written atomically every
``ckpt_every_n_steps`` optimiser steps and after every validation. Exit status: 0 done, 2 config
error (or nothing to resume), 3 non-finite loss under ``nan_policy=stop``, 4 a bad data file
(named, left in place), 143 (``SIGTERM_EXIT``) stopped by SIGTERM after saving a checkpoint.
"""

from __future__ import annotations

import json
import logging
import math
import shutil
import sys
import warnings
from pathlib import Path
from typing import Any

import hydra
import lightning as L
from hydra import compose, initialize_config_dir
from hydra.core.hydra_config import HydraConfig
from hydra.errors import (
    ConfigCompositionException,
    InstantiationException,
    MissingConfigException,
    OverrideParseException,
)
from hydra.utils import instantiate
from lightning.pytorch.utilities import rank_zero_only
from lightning.pytorch.utilities.exceptions import SIGTERMException
from omegaconf import DictConfig, OmegaConf

from pedpnp.core.paths import CONF_DIR
from pedpnp.core.results import write_metrics
from pedpnp.data.simtown.generate import DataFileError
from pedpnp.runs.config_check import ConfigError, check_config
from pedpnp.runs.logger import (
    CONFIG_HASH_TAG,
    OUT_DIR_TAG,
    RUN_RECORD,
    ResumeError,
    config_hash,
    find_resume,
    run_name,
    run_tags,
)
from pedpnp.training.callbacks import (
    SIGTERM_EXIT,
    AtomicCheckpointIO,
    NonFiniteLossError,
    ResumeCheckpoint,
    StepSeeds,
)
from pedpnp.training.factory import build
from pedpnp.training.module import PnPModule, metrics_meta

log = logging.getLogger(__name__)


def flatten(cfg: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"a": {"b": 1}}`` -> ``{"a.b": 1}`` (MLflow params are flat)."""
    out: dict[str, Any] = {}
    for key, value in cfg.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(flatten(value, f"{name}."))
        else:
            out[name] = value
    return out


def write_outputs(
    out_dir: Path, checkpoint: L.pytorch.callbacks.ModelCheckpoint, module: PnPModule, run_id: str
) -> None:
    """The run's fixed-name outputs (what the DVC ``train`` stage declares): ``model.ckpt``, a
    copy of the checkpoint that was tested (best, else last), and ``metrics.json``, the test
    metrics in :mod:`pedpnp.evaluate`'s schema."""

    source = checkpoint.best_model_path or checkpoint.last_model_path
    if source:
        tmp = out_dir / "model.ckpt.tmp"
        shutil.copyfile(source, tmp)
        tmp.replace(out_dir / "model.ckpt")
    result = module.results.get("test")
    if result is not None:
        write_metrics(
            out_dir / "metrics.json", metrics_meta(module, source, run_id), result["scalars"]
        )


def make_logger(cfg: DictConfig, out_dir: Path, run_id: str | None, cfg_hash: str) -> Any:
    """The configured logger; Lightning's MLflow logger becomes
    :class:`~pedpnp.runs.logger.ResilientMLFlowLogger` (training goes on when MLflow is down, with
    the metrics in ``out_dir``), reopening ``run_id`` when resuming."""
    tags = {**run_tags(cfg), CONFIG_HASH_TAG: cfg_hash, OUT_DIR_TAG: str(out_dir.resolve())}
    extra: dict[str, Any] = {"tags": tags, "run_name": run_name(cfg)}
    if str(cfg.logger.get("_target_", "")).endswith("MLFlowLogger"):
        extra.update(
            _target_="pedpnp.runs.logger.ResilientMLFlowLogger",
            fallback_dir=str(out_dir),
            run_id=run_id,
        )
    return instantiate(cfg.logger, **extra)


def run(cfg: DictConfig) -> float:
    """Fit, validate and test as ``cfg`` says; returns the best ``cfg.optimized_metric``."""
    L.seed_everything(cfg.seed, workers=True)
    out_dir = Path(HydraConfig.get().runtime.output_dir)
    try:
        datamodule, module = build(cfg)
    except (ValueError, InstantiationException) as err:  # constructors validate their ranges
        cause = err.__cause__ if isinstance(err, InstantiationException) and err.__cause__ else err
        where = getattr(err, "full_key", None)
        log.error("config error: %s%s", f"{where}: " if where else "", cause)
        sys.exit(2)
    cfg_hash = config_hash(cfg)
    run_id = None
    if cfg.get("resume", False):
        try:
            run_id, out_dir = find_resume(
                cfg_hash, out_dir, cfg.logger.get("tracking_uri", ""), cfg.experiment_name
            )
        except ResumeError as err:
            log.error("%s", err)
            sys.exit(2)
        log.info("resuming MLflow run %s in %s", run_id, out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    logger = make_logger(cfg, out_dir, run_id, cfg_hash)
    if run_id is not None:
        logger.experiment.update_run(run_id, status="RUNNING")
    params = OmegaConf.to_container(cfg, resolve=True)
    params.pop("resume", None)  # MLflow refuses a param that changes within a run
    logger.log_hyperparams(flatten(params))
    if rank_zero_only.rank == 0:  # DDP ranks > 0 (re-launched, or SLURM tasks) write nothing
        record = {
            "run_id": logger.run_id,
            "config_hash": cfg_hash,
            "out_dir": str(out_dir.resolve()),
        }
        (out_dir / RUN_RECORD).write_text(json.dumps(record, indent=1) + "\n")
        config_path = out_dir / "config.yaml"
        config_path.write_text(OmegaConf.to_yaml(cfg, resolve=True))
        logger.experiment.log_artifact(logger.run_id, str(config_path))

    ckpt_dir = out_dir / "checkpoints"
    checkpoint = L.pytorch.callbacks.ModelCheckpoint(
        dirpath=ckpt_dir,
        monitor=cfg.optimized_metric,
        mode=cfg.optimized_mode,
        save_last=True,
        enable_version_counter=False,  # last.ckpt is shared with ResumeCheckpoint: overwrite it
    )
    periodic = ResumeCheckpoint(ckpt_dir, int(cfg.get("ckpt_every_n_steps", 0)))
    callbacks = [StepSeeds(cfg.seed), periodic, checkpoint]
    trainer = instantiate(
        cfg.trainer, logger=logger, callbacks=callbacks, plugins=[AtomicCheckpointIO()]
    )
    ckpt_path = None
    if run_id is not None:
        if periodic.last_path.is_file():
            ckpt_path = str(periodic.last_path)
        else:
            log.warning("resume: %s does not exist; training from the start", periodic.last_path)
    if getattr(datamodule, "resumable_order", False):  # EpochSampler restores mid-epoch order
        warnings.filterwarnings("ignore", message=".*resuming from a checkpoint that ended before")
    try:
        trainer.fit(module, datamodule=datamodule, ckpt_path=ckpt_path)
    except NonFiniteLossError as err:
        log.error(
            "%s; last good state: %s; fix the cause or set nan_policy=skip",
            err,
            ckpt_dir / f"nonfinite-step{err.global_step}.ckpt",
        )
        sys.exit(3)
    except DataFileError as err:  # a truncated / corrupt cache file, a malformed source row
        log.error("data error: %s", err)
        sys.exit(4)
    except SIGTERMException:
        log.warning(
            "SIGTERM: stopped at global step %d; %s holds the last checkpoint; continue with the "
            "same command plus resume=true (exit status %d)",
            trainer.global_step,
            periodic.last_path,
            SIGTERM_EXIT,
        )
        sys.exit(SIGTERM_EXIT)
    best = checkpoint.best_model_score
    ckpt = "best" if checkpoint.best_model_path else None
    try:
        trainer.test(module, datamodule=datamodule, ckpt_path=ckpt)
    except SIGTERMException:
        log.warning("SIGTERM during test; rerun with resume=true to test again")
        sys.exit(SIGTERM_EXIT)
    if trainer.is_global_zero:
        write_outputs(out_dir, checkpoint, module, logger.run_id)
    value = float(best) if best is not None else float("nan")
    if math.isnan(value):
        value = float(trainer.callback_metrics.get(cfg.optimized_metric, float("nan")))
    log.info("%s = %.4f (run %s)", cfg.optimized_metric, value, logger.run_id)
    return value


@hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name="config")
def main(cfg: DictConfig) -> float:
    try:
        check_config(cfg)
    except ConfigError as err:
        log.error("config error: %s", err)
        sys.exit(2)
    return run(cfg)


def cli() -> None:
    """Entry point: composition errors (unknown option, key or override) exit with status 2 and
    one message, like every other config error; then Hydra runs as usual."""
    args = sys.argv[1:]
    if not any(a.startswith("-") for a in args):  # a single run (sweeps compose per job)
        try:
            with initialize_config_dir(version_base="1.3", config_dir=str(CONF_DIR)):
                compose("config", overrides=args)
        except (ConfigCompositionException, MissingConfigException, OverrideParseException) as err:
            print(f"config error: {err}", file=sys.stderr)
            sys.exit(2)
    main()


if __name__ == "__main__":
    cli()
