"""``python -m pedpnp.train``: compose the config, fit, validate, test, return the optimised metric.

Hydra composes ``conf/config.yaml`` with the groups ``paths data model backbone loss curriculum
trainer callbacks logger scale`` (and ``+experiment=<row>``, a row of the paper's tables); any key
can be overridden on the command line, and ``-m`` runs a multirun sweep (``+sweep=<name>``). The
Lightning callbacks are ``conf/callbacks/default.yaml``'s entries and the logger is
``conf/logger/<name>.yaml``'s ``_target_`` (``logger=csv``; ``~logger`` for none).
The return value is the best validation value of ``optimized_metric`` (for sweepers).

Reliability (README, "Failure and recovery"): ``resume=true`` continues the newest run of the
same config (:func:`pedpnp.runs.resume.config_hash`) from its ``checkpoints/last.ckpt`` in the same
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
from typing import Any, NoReturn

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
from hydra.types import RunMode
from hydra.utils import get_object, instantiate
from lightning.pytorch.loggers import MLFlowLogger
from lightning.pytorch.utilities import rank_zero_only
from lightning.pytorch.utilities.exceptions import SIGTERMException
from omegaconf import DictConfig, OmegaConf, open_dict

from pedpnp.cli._errors import data_error, exit_data_error
from pedpnp.core.io import atomic_write
from pedpnp.core.paths import CONF_DIR
from pedpnp.core.results import write_metrics
from pedpnp.data.cache import DataFileError
from pedpnp.runs.config_check import ConfigError, check_config, parameters
from pedpnp.runs.resume import (
    CONFIG_HASH_TAG,
    OUT_DIR_TAG,
    RUN_RECORD,
    ResumeError,
    config_hash,
    find_resume,
)
from pedpnp.runs.tags import run_name, run_tags
from pedpnp.training.callbacks import (
    SIGTERM_EXIT,
    AtomicCheckpointIO,
    NonFiniteLossError,
    ResumeCheckpoint,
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
    out_dir: Path,
    checkpoint: L.pytorch.callbacks.ModelCheckpoint | None,
    module: PnPModule,
    run_id: str | None,
) -> None:
    """The run's fixed-name outputs (what the DVC ``train`` stage declares): ``model.ckpt``, a
    copy of the checkpoint that was tested (best, else last), and ``metrics.json``, the test
    metrics in :mod:`pedpnp.evaluate`'s schema."""

    source = (checkpoint.best_model_path or checkpoint.last_model_path) if checkpoint else ""
    if source:
        atomic_write(out_dir / "model.ckpt", lambda tmp: shutil.copyfile(source, tmp))
    result = module.results.get("test")
    if result is not None:
        write_metrics(
            out_dir / "metrics.json", metrics_meta(module, source, run_id), result["scalars"]
        )


def make_logger(cfg: DictConfig, out_dir: Path, run_id: str | None, cfg_hash: str) -> Any:
    """The configured logger (``None`` without one: ``~logger``). Those that take them get the run's
    tags and name; an MLflow logger (``conf/logger/mlflow.yaml``: ResilientMLFlowLogger, training
    goes on when MLflow is down) also its output folder and, when resuming, ``run_id``."""
    if cfg.get("logger") is None:
        return None
    tags = {**run_tags(cfg), CONFIG_HASH_TAG: cfg_hash, OUT_DIR_TAG: str(out_dir.resolve())}
    extra = {
        "tags": tags,
        "run_name": run_name(cfg),
        "run_id": run_id,
        "fallback_dir": str(out_dir),
    }
    takes = set(parameters(get_object(cfg.logger._target_))[0])
    return instantiate(cfg.logger, **{k: v for k, v in extra.items() if k in takes})


def make_callbacks(cfg: DictConfig) -> list[L.Callback]:
    """``cfg.callbacks``'s entries, instantiated in order (null entries left out)."""
    node = cfg.get("callbacks") or {}
    return [instantiate(c) for c in node.values() if c is not None]


def _exit(status: int, msg: str, *args: Any) -> NoReturn:
    log.error(msg, *args)
    sys.exit(status)


def _build(cfg: DictConfig) -> tuple[L.LightningDataModule, PnPModule]:
    """:func:`pedpnp.training.factory.build`; a value a constructor refuses exits with status 2."""
    try:
        return build(cfg)
    except (ValueError, InstantiationException) as err:  # constructors validate their ranges
        if (bad := data_error(err)) is not None:  # a data file the constructor read: status 4
            exit_data_error(bad)
        cause = err.__cause__ if isinstance(err, InstantiationException) and err.__cause__ else err
        where = getattr(err, "full_key", None)
        _exit(2, "config error: %s%s", f"{where}: " if where else "", cause)


def _resume(cfg: DictConfig, cfg_hash: str, out_dir: Path) -> tuple[str | None, Path]:
    """``(run_id, out_dir)`` of the run to continue under ``resume=true``, else ``(None, out_dir)``;
    ``paths.output_dir`` is pointed at the resumed run's folder."""
    if not cfg.get("resume", False):
        return None, out_dir
    uri = (cfg.get("logger") or {}).get("tracking_uri", "")
    try:
        run_id, out_dir = find_resume(cfg_hash, out_dir, uri, cfg.experiment_name)
    except ResumeError as err:
        _exit(2, "%s", err)
    with open_dict(cfg):
        cfg.paths.output_dir = str(out_dir)
    log.info("resuming MLflow run %s in %s", run_id, out_dir)
    return run_id, out_dir


def _record(cfg: DictConfig, logger: Any, out_dir: Path, cfg_hash: str, resumed: bool) -> None:
    """Params to the logger; on rank 0 the run record and the resolved ``config.yaml``."""
    mlflow = isinstance(logger, MLFlowLogger)
    if resumed and mlflow:
        logger.experiment.update_run(logger.run_id, status="RUNNING")
    params = OmegaConf.to_container(cfg, resolve=True)
    params.pop("resume", None)  # MLflow refuses a param that changes within a run
    if logger is not None:
        logger.log_hyperparams(flatten(params))
    if rank_zero_only.rank != 0:  # DDP ranks > 0 (re-launched, or SLURM tasks) write nothing
        return
    record = {"run_id": _run_id(logger), "config_hash": cfg_hash, "out_dir": str(out_dir.resolve())}
    (out_dir / RUN_RECORD).write_text(json.dumps(record, indent=1) + "\n")
    config_path = out_dir / "config.yaml"
    config_path.write_text(OmegaConf.to_yaml(cfg, resolve=True))
    if mlflow:
        logger.experiment.log_artifact(logger.run_id, str(config_path))


def _run_id(logger: Any) -> str | None:
    """The MLflow run id (else the logger's version, else ``None``)."""
    value = getattr(logger, "run_id", None) or getattr(logger, "version", None)
    return None if value is None else str(value)


def _fit(trainer: L.Trainer, module: PnPModule, datamodule: Any, ckpt_path: str | None) -> None:
    """``trainer.fit``; the known failures exit with their status (module docstring)."""
    last = _last_checkpoint(trainer)
    try:
        trainer.fit(module, datamodule=datamodule, ckpt_path=ckpt_path)
    except NonFiniteLossError as err:
        where = last.parent / f"nonfinite-step{err.global_step}.ckpt"
        if err.weights_ok:
            _exit(3, "%s; last good state: %s; fix the cause or set nan_policy=skip", err, where)
        _exit(
            3,
            "%s; the state before that step is in %s (its weights already give NaN/Inf; %s holds "
            "an earlier one if it exists); fix the cause (e.g. a lower optim.lr)",
            err,
            where,
            last,
        )
    except DataFileError as err:  # a truncated / corrupt cache file, a malformed source row
        exit_data_error(err)
    except SIGTERMException:
        log.warning(
            "SIGTERM: stopped at global step %d; %s holds the last checkpoint; continue with the "
            "same command plus resume=true (exit status %d)",
            trainer.global_step,
            last,
            SIGTERM_EXIT,
        )
        sys.exit(SIGTERM_EXIT)


def _last_checkpoint(trainer: L.Trainer) -> Path:
    """Where ``last.ckpt`` is written: ResumeCheckpoint's, else ModelCheckpoint's folder."""
    for cb in trainer.callbacks:
        if isinstance(cb, ResumeCheckpoint):
            return cb.last_path
    folder = getattr(trainer.checkpoint_callback, "dirpath", None) or "checkpoints"
    return Path(folder) / "last.ckpt"


def run(cfg: DictConfig) -> float:
    """Fit, validate and test as ``cfg`` says; returns the best ``cfg.optimized_metric``."""
    L.seed_everything(cfg.seed, workers=True)
    datamodule, module = _build(cfg)
    cfg_hash = config_hash(cfg)
    run_id, out_dir = _resume(cfg, cfg_hash, Path(HydraConfig.get().runtime.output_dir))
    out_dir.mkdir(parents=True, exist_ok=True)
    logger = make_logger(cfg, out_dir, run_id, cfg_hash)
    try:
        return _run_logged(cfg, datamodule, module, logger, out_dir, cfg_hash, run_id)
    except BaseException as err:  # every way out ends the run, then re-raised
        _end_failed_run(logger, err)
        raise


def _end_failed_run(logger: Any, err: BaseException) -> None:
    """Mark the logger's run ended by ``err``: ``KILLED`` for Ctrl-C, else ``FAILED`` (also for the
    mapped exit statuses, SIGTERM included: ``resume=true`` sets it RUNNING again). A run Lightning
    already ended is set again (idempotent); a failure to do so is a warning only."""
    if logger is None or (isinstance(err, SystemExit) and err.code in (0, None)):
        return
    status = "KILLED" if isinstance(err, KeyboardInterrupt) else "failed"
    try:
        logger.finalize(status)
    except Exception as fin:  # never hide the original error
        log.warning("could not mark the run %s: %s: %s", status, type(fin).__name__, fin)


def _run_logged(
    cfg: DictConfig,
    datamodule: L.LightningDataModule,
    module: PnPModule,
    logger: Any,
    out_dir: Path,
    cfg_hash: str,
    run_id: str | None,
) -> float:
    """:func:`run` once the logger exists: record, fit, test, write the outputs."""
    _record(cfg, logger, out_dir, cfg_hash, resumed=run_id is not None)
    trainer = instantiate(
        cfg.trainer,
        logger=logger if logger is not None else False,
        callbacks=make_callbacks(cfg),
        plugins=[AtomicCheckpointIO()],
    )
    ckpt_path, last = None, _last_checkpoint(trainer)
    if run_id is not None:
        if last.is_file():
            ckpt_path = str(last)
        else:
            log.warning("resume: %s does not exist; training from the start", last)
    if getattr(datamodule, "resumable_order", False):  # EpochSampler restores mid-epoch order
        warnings.filterwarnings("ignore", message=".*resuming from a checkpoint that ended before")
    _fit(trainer, module, datamodule, ckpt_path)
    checkpoint = trainer.checkpoint_callback
    best = getattr(checkpoint, "best_model_score", None)
    ckpt = "best" if getattr(checkpoint, "best_model_path", "") else None
    try:
        trainer.test(module, datamodule=datamodule, ckpt_path=ckpt)
    except SIGTERMException:
        log.warning("SIGTERM during test; rerun with resume=true to test again")
        sys.exit(SIGTERM_EXIT)
    if trainer.is_global_zero:
        write_outputs(out_dir, checkpoint, module, _run_id(logger))
    value = float(best) if best is not None else float("nan")
    if math.isnan(value):
        value = float(trainer.callback_metrics.get(cfg.optimized_metric, float("nan")))
    log.info("%s = %.4f (run %s)", cfg.optimized_metric, value, _run_id(logger))
    return value


@hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name="config")
def main(cfg: DictConfig) -> float:
    try:
        check_config(cfg)
    except ConfigError as err:
        log.error("config error: %s", err)
        sys.exit(2)
    try:
        return run(cfg)
    except Exception as err:  # unmapped failures: one paragraph, status 1
        _exit_failed(err)


def _log_file() -> Path | None:
    """The run's log file (Hydra's ``<output dir>/<job name>.log``), else ``None``."""
    for handler in logging.getLogger().handlers:
        if isinstance(handler, logging.FileHandler):
            return Path(handler.baseFilename)
    try:
        hc = HydraConfig.get()
    except ValueError:  # not under Hydra
        return None
    return Path(hc.runtime.output_dir) / f"{hc.job.name}.log"


def _exit_failed(err: Exception) -> NoReturn:
    """``run failed: <type>: <message> (log: <file>)`` on stderr, one paragraph, and exit status 1
    (the traceback goes to the log file only). In a multirun (``-m``) the error is re-raised
    instead, so that a sweeper counts the job as failed and goes on."""
    cause = err.__cause__ if isinstance(err, InstantiationException) and err.__cause__ else err
    text = " ".join(str(cause).split())
    where = _log_file()
    line = f"run failed: {type(cause).__name__}: {text} (log: {where or 'none'})"
    record = log.makeRecord(log.name, logging.ERROR, __file__, 0, line, (), sys.exc_info())
    for handler in logging.getLogger().handlers:
        if isinstance(handler, logging.FileHandler):
            handler.handle(record)
    print(line, file=sys.stderr, flush=True)
    try:
        multirun = HydraConfig.get().mode == RunMode.MULTIRUN
    except ValueError:
        multirun = False
    if multirun:
        raise err
    sys.exit(1)


def cli() -> None:
    """Entry point: composition errors (unknown option, key or override) and what
    :func:`check_config` refuses exit with status 2 and one ``config error:`` line on stderr;
    then Hydra runs as usual."""
    args = sys.argv[1:]
    if not any(a.startswith("-") for a in args):  # a single run (sweeps compose per job)
        try:
            with initialize_config_dir(version_base="1.3", config_dir=str(CONF_DIR)):
                cfg = compose("config", overrides=args, return_hydra_config=True)
            check_config(cfg)  # the same check main() runs: its one line goes to stderr here
        except (ConfigCompositionException, MissingConfigException, OverrideParseException) as err:
            print(f"config error: {composition_message(err, args)}", file=sys.stderr)
            sys.exit(2)
        except ConfigError as err:
            print(f"config error: {err}", file=sys.stderr)
            sys.exit(2)
    main()


def composition_message(err: Exception, args: list[str]) -> str:
    """One line for a composition error: an unknown option with the group's options, a
    mistyped key with the nearest valid key, else Hydra's message on one line."""
    import difflib
    import re

    values = {a.split("=", 1)[0].lstrip("+~"): a.split("=", 1)[1] for a in args if "=" in a}
    missing = getattr(err, "missing_cfg_file", None)
    options = getattr(err, "options", None)
    if isinstance(err, MissingConfigException) and missing and options is not None:
        group, _, name = str(missing).rpartition("/")
        shown = ", ".join(o for o in options if not o.startswith("_"))
        key = next((k for k in values if k.lstrip("/") == group), group)
        return f"{key} = {name!r}: no such option of {group}; available: {shown}"
    found = re.match(r"Could not override '([^']+)'", str(err))
    if found:
        key = found.group(1)
        near = difflib.get_close_matches(key, _valid_keys(args), n=1)
        hint = f"did you mean {near[0]}?" if near else "no similar key (add a new one with +)"
        return f"{key} = {values.get(key, '?')}: unknown key; {hint}"
    return "; ".join(line.strip() for line in str(err).splitlines() if line.strip())


def _valid_keys(args: list[str]) -> list[str]:
    """Every dotted key of the config composed with ``args``'s group choices only."""
    groups = [a for a in args if "=" in a and "." not in a.split("=", 1)[0]]
    for overrides in (groups, []):
        try:
            with initialize_config_dir(version_base="1.3", config_dir=str(CONF_DIR)):
                cfg = compose("config", overrides=overrides)
            break
        except Exception:
            continue
    else:
        return []
    return list(flatten(OmegaConf.to_container(cfg, resolve=False)))  # type: ignore[arg-type]


if __name__ == "__main__":
    cli()
