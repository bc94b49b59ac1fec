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
``ckpt_every_n_steps`` optimiser steps and after every validation. The run folder's
``pedpnp_run.json`` (written first, MLflow or not) names the config hash, the checkpoint and the
MLflow run id, so a run that started while MLflow was unreachable resumes from its folder; the
folder is locked while a process trains in it (``pedpnp_run.lock``); ``resume=true`` of a finished
run says so and exits 0. Exit status: 0 done (or already finished), 2 config error (or nothing to
resume, or the folder in use by another live process), 3 non-finite loss under
``nan_policy=stop``, 4 a bad data file (named, left in place), 130 (``INTERRUPT_EXIT``) stopped by
Ctrl-C, 143 (``SIGTERM_EXIT``) stopped by SIGTERM after saving a checkpoint. ``resume=auto``
(DVC's train stage) continues the folder's own run when it is this config's and code's.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import math
import os
import shutil
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NoReturn

import hydra
import lightning as L
import torch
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

from pedpnp.cli._errors import (
    constructor_errors_exit,
    exit_config_error,
    exit_data_error,
    report_log_errors_once,
    stop_signals,
)
from pedpnp.core.io import atomic_write
from pedpnp.core.paths import CONF_DIR
from pedpnp.core.results import headline, write_metrics
from pedpnp.data.cache import DataFileError
from pedpnp.runs.config_check import ConfigError, check_config, parameters
from pedpnp.runs.logger import OFFLINE_LOG, PARAM_CHARS, ResilientMLFlowLogger, param_values
from pedpnp.runs.resume import (
    CONFIG_HASH_TAG,
    DONE,
    FINISHED,
    FRESH,
    OUT_DIR_TAG,
    RESUME,
    ResumeError,
    RunLock,
    RunLockedError,
    auto_plan,
    code_hash,
    config_hash,
    find_resume,
    is_finished,
    others,
    read_record,
    set_aside,
    update_record,
    write_record,
)
from pedpnp.runs.sweep import INTERRUPT_EXIT, interrupted, sweep_job
from pedpnp.runs.tags import run_name, run_tags
from pedpnp.training.callbacks import (
    DISK_FULL_ERRNOS,
    SIGTERM_EXIT,
    AtomicCheckpointIO,
    NonFiniteLossError,
    ResumeCheckpoint,
)
from pedpnp.training.checkpoint import (
    pick_resume_checkpoint,
    resume_candidates,
    unreadable_reason,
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


def make_logger(
    cfg: DictConfig, out_dir: Path, run_id: str | None, cfg_hash: str, offline: bool = False
) -> Any:
    """The configured logger (``None`` without one: ``~logger``). Those that take them get the run's
    tags and name; an MLflow logger (``conf/logger/mlflow.yaml``: ResilientMLFlowLogger, training
    goes on when MLflow is down) also its output folder and, when resuming, ``run_id``, or
    ``offline=True`` for a run that has only an offline log so far."""
    if cfg.get("logger") is None:
        return None
    tags = {**run_tags(cfg), CONFIG_HASH_TAG: cfg_hash, OUT_DIR_TAG: str(out_dir.resolve())}
    extra = {
        "tags": tags,
        "run_name": run_name(cfg),
        "run_id": run_id,
        "fallback_dir": str(out_dir),
    }
    if offline:
        extra["offline"] = True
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
    """:func:`pedpnp.training.factory.build`; a value a constructor refuses exits with status 2
    and one ``config error:`` line on stderr naming the config key, its value and what is
    allowed (:func:`pedpnp.cli._errors.constructor_error_message`)."""
    with constructor_errors_exit(cfg):
        return build(cfg)


@dataclass
class _Resumed:
    """The run ``resume=true`` continues: its MLflow run id (``None``: it never reached MLflow),
    folder and run record."""

    run_id: str | None
    out_dir: Path
    record: dict[str, Any] | None
    mode: str = "true"  # resume=true or resume=auto


def _resume(cfg: DictConfig, cfg_hash: str, out_dir: Path) -> _Resumed | None:
    """The run to continue under ``resume=true`` (:func:`pedpnp.runs.resume.find_resume`), else
    ``None``; nothing to resume exits with status 2."""
    if cfg.get("resume") is not True:
        return None
    uri = (cfg.get("logger") or {}).get("tracking_uri", "")
    try:
        run_id, out_dir = find_resume(cfg_hash, out_dir, uri, cfg.experiment_name)
    except ResumeError as err:
        _exit(2, "%s", err)
    record = read_record(out_dir)
    code = (record or {}).get("code_hash")
    if code is not None and code != code_hash():
        log.warning(
            "resume=true: pedpnp's code changed since this run started (code hash %s, now %s); "
            "continuing it with the new code",
            code,
            code_hash(),
        )
    return _Resumed(run_id, out_dir, record)


def _own_files(out_dir: Path) -> set[str]:
    """What this process made in ``out_dir`` before the run: Hydra's ``.hydra/`` and log file."""
    log_file = _log_file()
    own = {".hydra"}
    if log_file is not None and log_file.parent.resolve() == out_dir.resolve():
        own.add(log_file.name)
    return own


def _resume_auto(
    cfg: DictConfig, cfg_hash: str, out_dir: Path
) -> tuple[_Resumed | None, tuple[dict[str, Any] | None, str] | None]:
    """``resume=auto`` (the DVC ``train`` stage's mode), run under the folder's lock: the run in
    ``out_dir`` to continue (or report finished) when it is this config's and this code's, else
    ``None`` and, when another run's files are there, ``(its record, why)`` for :func:`_replace`
    (called once the new run's config has been built)."""
    record = read_record(out_dir)
    plan, why = auto_plan(out_dir, record, cfg_hash, code_hash(), _own_files(out_dir))
    if plan in (RESUME, DONE):
        log.info("resume=auto: %s holds %s", out_dir, why)
        return _Resumed((record or {}).get("run_id") or None, out_dir, record, "auto"), None
    if plan == FRESH or rank_zero_only.rank != 0:  # DDP ranks > 0 follow their rank 0
        return None, None
    return None, (record, why)


def _replace(out_dir: Path, record: dict[str, Any] | None, why: str) -> None:
    """Move another run's files from ``out_dir`` to ``<out_dir>.replaced-<time>`` (its record
    last) and mark its MLflow run KILLED if a kill left it RUNNING."""
    moved = set_aside(out_dir, _own_files(out_dir))
    log.warning(
        "resume=auto: %s held %s; its files are now in %s (delete that folder when it is no "
        "longer needed); starting a new run",
        out_dir,
        why,
        moved,
    )
    _end_replaced(record, moved)


def _end_replaced(record: dict[str, Any] | None, moved: Path) -> None:
    """Mark the replaced run's MLflow run KILLED when a kill left it RUNNING (tagged with where
    its files went); a store error is a warning only."""
    run_id, uri = (record or {}).get("run_id"), (record or {}).get("tracking_uri")
    if not run_id or not uri or (record or {}).get("status") != "running":
        return
    from pedpnp.core.mlflow_store import open_client
    from pedpnp.runs.logger import store_errors

    try:
        client = open_client(uri)
        if client.get_run(run_id).info.status == "RUNNING":
            client.set_tag(run_id, "pedpnp.replaced", str(moved.resolve()))
            client.set_terminated(run_id, "KILLED")
            log.info("resume=auto: MLflow run %s (left RUNNING by a kill) marked KILLED", run_id)
    except store_errors() as err:
        log.warning("resume=auto: could not mark MLflow run %s KILLED: %s", run_id, err)


def _say(line: str, stream: Any = sys.stdout) -> None:
    """``line`` as it is on ``stream`` and into the run's log file."""
    record = log.makeRecord(log.name, logging.INFO, __file__, 0, line, (), None)
    for handler in logging.getLogger().handlers:
        if isinstance(handler, logging.FileHandler):
            handler.handle(record)
    print(line, file=stream, flush=True)


@contextlib.contextmanager
def _locked(out_dir: Path) -> Iterator[None]:
    """Hold ``out_dir``'s lock (:class:`pedpnp.runs.resume.RunLock`) on rank 0 (DDP ranks > 0
    share their rank 0's folder). A live holder: one line on stderr naming the folder and its
    PID, exit status 2."""
    if rank_zero_only.rank != 0:
        yield
        return
    lock = RunLock(out_dir)
    try:
        lock.acquire()
    except RunLockedError as err:
        _say(str(err), sys.stderr)
        sys.exit(2)
    try:
        yield
    finally:
        lock.release()


def _start_record(
    cfg: DictConfig, out_dir: Path, cfg_hash: str, resumed: _Resumed | None, checkpoint: Path
) -> None:
    """The run record (:data:`pedpnp.runs.resume.RUN_RECORD`), written before anything else of the
    run: config hash, folder, resume checkpoint, MLflow run id (``null`` until known), status."""
    if rank_zero_only.rank != 0:
        return
    before = resumed.record if resumed is not None else None
    logger = cfg.get("logger") or {}
    write_record(
        out_dir,
        {
            "config_hash": cfg_hash,
            "code_hash": code_hash(),
            "out_dir": str(out_dir.resolve()),
            "checkpoint": str(checkpoint.resolve()),
            "run_id": resumed.run_id if resumed is not None else None,
            "status": "running",
            "tracking_uri": logger.get("tracking_uri"),
            "experiment": cfg.get("experiment_name"),
            "started": (before or {}).get("started") or time.time(),
            "updated": time.time(),
            "pid": os.getpid(),
        },
    )


def _rotate_offline_log(out_dir: Path) -> None:
    """A new run in a folder that holds an earlier run's offline log: that log is renamed, so
    that an import never mixes two runs (import it with ``pedpnp-mlflow-import <that file>``)."""
    old = out_dir / OFFLINE_LOG
    if rank_zero_only.rank != 0 or not old.is_file():
        return
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(old.stat().st_mtime))
    new = old.with_name(f"{old.stem}.{stamp}{old.suffix}")
    old.rename(new)
    log.warning("%s held an earlier run's offline MLflow log: renamed to %s", old, new)


def _record(cfg: DictConfig, logger: Any, out_dir: Path, resumed: bool) -> None:
    """Params to the logger; on rank 0 the run id into the run record and the resolved
    ``config.yaml``."""
    mlflow = isinstance(logger, MLFlowLogger)
    if resumed and mlflow:
        logger.experiment.update_run(logger.run_id, status="RUNNING")
    params = OmegaConf.to_container(cfg, resolve=True)
    params.pop("resume", None)  # MLflow refuses a param that changes within a run
    if logger is not None:
        flat, long = param_values(flatten(params))
        if long:
            log.info("params over %d characters, shortened in MLflow (the whole values are in "
                     "the run's config.yaml artifact): %s", PARAM_CHARS, ", ".join(long))  # fmt: skip
        logger.log_hyperparams(flat)
    if rank_zero_only.rank != 0:  # DDP ranks > 0 (re-launched, or SLURM tasks) write nothing
        return
    update_record(
        out_dir, run_id=_run_id(logger), mlflow_offline=bool(getattr(logger, "offline", False))
    )
    config_path = out_dir / "config.yaml"
    config_path.write_text(OmegaConf.to_yaml(cfg, resolve=True))
    if mlflow:
        logger.experiment.log_artifact(logger.run_id, str(config_path))


def _run_id(logger: Any) -> str | None:
    """The MLflow run id (else the logger's version, else ``None``)."""
    value = getattr(logger, "run_id", None) or getattr(logger, "version", None)
    return None if value is None else str(value)


@contextlib.contextmanager
def data_errors() -> Iterator[None]:
    """Run the block; a bad data file (a truncated or corrupt cache file, a malformed source row,
    a file where the cache needs a folder) exits with status 4 and one line naming it."""
    try:
        yield
    except DataFileError as err:
        exit_data_error(err)
    except (FileExistsError, NotADirectoryError, IsADirectoryError) as err:
        if not err.filename:  # only a path conflict in the data cache is a data error
            raise
        exit_data_error(
            DataFileError(
                f"{err.filename}: {err.strerror} (a file where the data cache needs a folder, or "
                "the reverse); move or delete it to have it regenerated"
            )
        )


def _fit(trainer: L.Trainer, module: PnPModule, datamodule: Any, ckpt_path: str | None) -> None:
    """``trainer.fit``; the known failures exit with their status (module docstring)."""
    last = _last_checkpoint(trainer)
    try:
        with data_errors():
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
    except SIGTERMException:
        log.warning(
            "SIGTERM: stopped at global step %d; %s holds the last checkpoint; continue with the "
            "same command plus resume=true (exit status %d)",
            trainer.global_step,
            last,
            SIGTERM_EXIT,
        )
        sys.exit(SIGTERM_EXIT)
    except SystemExit as err:
        if not interrupted(err):
            raise
        _exit_interrupted(f"at global step {trainer.global_step}; {last} holds the last checkpoint")


def _exit_interrupted(where: str) -> NoReturn:
    """Ctrl-C: Lightning shut down (it exits 1); one warning, exit status ``INTERRUPT_EXIT``
    (:func:`run` marks the run killed, MLflow KILLED)."""
    log.warning(
        "Ctrl-C: stopped %s; continue with the same command plus resume=true (exit status %d)",
        where,
        INTERRUPT_EXIT,
    )
    sys.exit(INTERRUPT_EXIT)


def _resume_from(last: Path) -> str:
    """The checkpoint ``resume=true`` continues from: ``last``, or when it is unreadable (a kill
    while it was copied in) or missing (a full disk while it was written) the newest readable
    checkpoint beside it, with one warning; an unreadable ``last`` is then kept as
    ``last.ckpt.unreadable-<time>`` (the next save would replace it). None readable: exit status
    4 and one line naming ``last``; nothing is changed."""
    if not last.exists():
        chosen = next((p for p in resume_candidates(last) if unreadable_reason(p) is None), None)
        if chosen is None:
            exit_data_error(
                DataFileError(
                    f"{last} does not exist and no other checkpoint in {last.parent} is readable; "
                    "resume=true cannot continue the run: start it without resume=true"
                )
            )
        log.warning(
            "resume: %s does not exist (its write failed?); resuming from %s, the newest readable "
            "checkpoint in %s",
            last,
            chosen.name,
            last.parent,
        )
        return str(chosen)
    chosen, why = pick_resume_checkpoint(last)
    if why is None:
        return str(last)
    if chosen is None:
        exit_data_error(
            DataFileError(
                f"{last}: not a readable checkpoint ({why}), and no other checkpoint in "
                f"{last.parent} is; resume=true cannot continue the run: delete it or start "
                "without resume=true"
            )
        )
    kept = last.with_name(f"{last.name}.unreadable-{time.strftime('%Y%m%d-%H%M%S')}")
    if rank_zero_only.rank == 0:  # DDP ranks > 0 share their rank 0's folder
        last.rename(kept)
    log.warning(
        "resume: %s is not a readable checkpoint (%s); kept as %s; resuming from %s, the newest "
        "readable checkpoint in %s",
        last,
        why,
        kept.name,
        chosen.name,
        last.parent,
    )
    return str(chosen)


def _last_checkpoint(trainer: L.Trainer) -> Path:
    """Where ``last.ckpt`` is written: ResumeCheckpoint's, else ModelCheckpoint's folder."""
    for cb in trainer.callbacks:
        if isinstance(cb, ResumeCheckpoint):
            return cb.last_path
    folder = getattr(trainer.checkpoint_callback, "dirpath", None) or "checkpoints"
    return Path(folder) / "last.ckpt"


def _checkpoint_path(cfg: DictConfig, out_dir: Path) -> Path:
    """Where the run's resume checkpoint ``last.ckpt`` goes: ResumeCheckpoint's folder, else
    ModelCheckpoint's, else ``<out_dir>/checkpoints`` (as :func:`_last_checkpoint` finds it)."""
    node = cfg.get("callbacks") or {}
    for suffix in ("ResumeCheckpoint", "ModelCheckpoint"):
        for c in node.values():
            if c is not None and str(c.get("_target_", "")).endswith(suffix) and c.get("dirpath"):
                return Path(str(c.dirpath)) / "last.ckpt"
    return out_dir / "checkpoints" / "last.ckpt"


def run(cfg: DictConfig) -> float:
    """Fit, validate and test as ``cfg`` says; returns the best ``cfg.optimized_metric``. The
    output folder is locked while the run is in it; ``resume=true`` of a finished run says so and
    returns its best value without training or testing."""
    report_log_errors_once()
    cfg_hash = config_hash(cfg)
    out_dir = Path(HydraConfig.get().runtime.output_dir)
    resumed = _resume(cfg, cfg_hash, out_dir)
    if resumed is not None:
        out_dir = resumed.out_dir
    return _run_in(cfg, cfg_hash, out_dir, resumed)


#: Whether the run folder existed before Hydra made it: set by :func:`cli` from an explicit
#: ``hydra.run.dir`` (``outputs/<time>/`` is always new); unknown (``True``) otherwise.
_RUN_DIR_EXISTED = True


def _remove_new_folder(out_dir: Path) -> None:
    """After a constructor's config error (run under the folder's lock): remove ``out_dir`` when
    Hydra made it for this single run and it holds only Hydra's files and the lock, so that a bad
    config writes nothing."""
    if _RUN_DIR_EXISTED or _multirun() or others(out_dir, _own_files(out_dir)):
        return
    shutil.rmtree(out_dir, ignore_errors=True)
    if out_dir.parent.name == "outputs" and out_dir.parent.resolve() != Path.cwd():
        with contextlib.suppress(OSError):  # Hydra's default parent, if now empty
            out_dir.parent.rmdir()


def _run_in(cfg: DictConfig, cfg_hash: str, out_dir: Path, resumed: _Resumed | None) -> float:
    """:func:`run` in ``out_dir``, under its lock (``resume=auto`` decides there)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    replace = None
    with _locked(out_dir):
        if cfg.get("resume") == "auto":
            resumed, replace = _resume_auto(cfg, cfg_hash, out_dir)
        L.seed_everything(cfg.seed, workers=True, verbose=False)  # stderr: errors only
        log.info("seed %d", cfg.seed)
        if resumed is not None:
            with open_dict(cfg):
                cfg.paths.output_dir = str(out_dir)
            resumed.record = read_record(out_dir)  # read again: the lock is ours now
            if is_finished(out_dir, resumed.record):
                return _finished(resumed)
            if resumed.run_id is not None:
                log.info("resuming MLflow run %s in %s", resumed.run_id, out_dir)
            else:
                log.info("resuming the run in %s from its folder (it has no MLflow run)", out_dir)
        stops = (  # one sweep job is stopped by the launcher's own handling instead
            contextlib.nullcontext()
            if _multirun()
            else stop_signals(
                "train while it built the data and the network",
                "nothing was trained and the scene files written are complete; rerun the same "
                "command",
            )
        )
        try:
            with stops:
                datamodule, module = _build(cfg)
                if _local_rank_zero():  # the cache now, before an MLflow run exists (fit's own
                    with data_errors():  # prepare_data then finds it complete)
                        datamodule.prepare_data()
        except SystemExit as err:
            if err.code == 2 and resumed is None and replace is None:
                _remove_new_folder(out_dir)
            raise
        if replace is not None:  # only now: a config error above leaves the earlier run in place
            _replace(out_dir, *replace)
        if resumed is None:
            _rotate_offline_log(out_dir)
        _start_record(cfg, out_dir, cfg_hash, resumed, _checkpoint_path(cfg, out_dir))
        run_id = resumed.run_id if resumed is not None else None
        offline = resumed is not None and run_id is None and (out_dir / OFFLINE_LOG).is_file()
        logger = make_logger(cfg, out_dir, run_id, cfg_hash, offline=offline)
        try:
            return _run_logged(cfg, datamodule, module, logger, out_dir, resumed is not None)
        except BaseException as err:  # every way out ends the run, then re-raised
            _end_failed_run(logger, err)
            _mark_ended(out_dir, err)
            raise


def _local_rank_zero() -> bool:
    """Whether this process is its node's first (Lightning runs ``prepare_data`` there only;
    a DDP child or a SLURM task other than the first has ``LOCAL_RANK`` / ``SLURM_LOCALID`` set)."""
    return all(os.environ.get(k, "0") == "0" for k in ("LOCAL_RANK", "SLURM_LOCALID"))


def _finished(resumed: _Resumed) -> float:
    """``resume=true`` of a finished run: one line saying so and where its metrics are; returns
    its best ``optimized_metric`` (NaN when the record lacks it)."""
    out, record = resumed.out_dir, resumed.record or {}
    run_id = record.get("run_id") or resumed.run_id
    which = f" (MLflow run {run_id})" if run_id and record.get("tracking_uri") else ""
    if record.get("tested", True):
        where = f"its test metrics are in {out / 'metrics.json'}, its tested checkpoint is"
    else:
        where = "it was not tested (test=false), its checkpoint is"
    _say(
        f"resume={resumed.mode}: the run in {out}{which} is finished, nothing to resume; "
        f"{where} {out / 'model.ckpt'}"
    )
    best = record.get("best")
    return float(best) if isinstance(best, int | float) else float("nan")


def _mark_ended(out_dir: Path, err: BaseException) -> None:
    """The run record's status after ``err`` (``failed``; ``killed`` for Ctrl-C); a clean
    ``sys.exit(0)`` leaves it."""
    if rank_zero_only.rank != 0 or (isinstance(err, SystemExit) and err.code in (0, None)):
        return
    status = "killed" if interrupted(err) else "failed"
    code = err.code if isinstance(err, SystemExit) else None
    try:
        update_record(out_dir, status=status, exit_status=code, error=type(err).__name__)
    except OSError as fail:  # never hide the original error
        log.warning("could not update the run record: %s", fail)


def _end_failed_run(logger: Any, err: BaseException) -> None:
    """Mark the logger's run ended by ``err``: ``KILLED`` for Ctrl-C, else ``FAILED`` (also for the
    mapped exit statuses, SIGTERM included: ``resume=true`` sets it RUNNING again). A run Lightning
    already ended is set again (idempotent); a failure to do so is a warning only."""
    if logger is None or (isinstance(err, SystemExit) and err.code in (0, None)):
        return
    status = "KILLED" if interrupted(err) else "failed"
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
    resumed: bool,
) -> float:
    """:func:`run` once the logger exists: record, fit, test, write the outputs. The MLflow run
    is FINISHED only once the test metrics, ``model.ckpt`` and ``metrics.json`` are written (not
    when Lightning ends ``fit``): a run killed during its test stays RUNNING and resumes."""
    if isinstance(logger, ResilientMLFlowLogger):
        logger.hold_finish()
    _record(cfg, logger, out_dir, resumed)
    trainer = instantiate(
        cfg.trainer,
        logger=logger if logger is not None else False,
        callbacks=make_callbacks(cfg),
        plugins=[AtomicCheckpointIO()],
    )
    ckpt_path, last = None, _last_checkpoint(trainer)
    if resumed:
        if last.is_file() or resume_candidates(last):
            ckpt_path = _resume_from(last)
        else:
            log.warning("resume: %s does not exist; training from the start", last)
    _fit(trainer, module, datamodule, ckpt_path)
    skipped = int(getattr(module, "skipped_steps", 0))
    if skipped and skipped >= trainer.global_step:  # nan_policy=skip dropped every update
        _exit(
            3,
            "non-finite loss: nan_policy=skip skipped all %d training steps, the network was "
            "never updated (its weights are the initial ones; nothing is tested); fix the cause "
            "(see the warnings above)",
            skipped,
        )
    checkpoint = trainer.checkpoint_callback
    best = getattr(checkpoint, "best_model_score", None)
    ckpt = "best" if getattr(checkpoint, "best_model_path", "") else None
    tested = bool(cfg.get("test", True))
    try:
        if tested:
            trainer.test(module, datamodule=datamodule, ckpt_path=ckpt, verbose=False)
    except SIGTERMException:
        log.warning("SIGTERM during test; rerun with resume=true to test again")
        sys.exit(SIGTERM_EXIT)
    except SystemExit as err:
        if not interrupted(err):
            raise
        _exit_interrupted("during test (training is done; resume=true tests again)")
    value = float(best) if best is not None else float("nan")
    if math.isnan(value):
        value = float(trainer.callback_metrics.get(cfg.optimized_metric, float("nan")))
    if trainer.is_global_zero:
        write_outputs(out_dir, checkpoint, module, _run_id(logger))
        best_value = None if math.isnan(value) else value
        update_record(
            out_dir, status=FINISHED, best=best_value, exit_status=0, error=None, tested=tested
        )
    if isinstance(logger, ResilientMLFlowLogger):
        logger.finish()
    test = module.results.get("test")
    if trainer.is_global_zero and not tested:
        log.info("not tested (test=false); its checkpoint is %s: python -m pedpnp.evaluate "
                 "ckpt=%s tests it", out_dir / "model.ckpt", out_dir / "model.ckpt")  # fmt: skip
    if trainer.is_global_zero and test is not None:
        for line in headline(test["scalars"]):
            log.info("test: %s", line)
        log.info("every test metric (docs/metrics.md): %s; figures: the MLflow run's "
                 "artifacts (mlflow ui), or python -m pedpnp.evaluate ckpt=%s for PNGs",
                 out_dir / "metrics.json", out_dir / "model.ckpt")  # fmt: skip
    log.info("%s = %.4f (run %s)", cfg.optimized_metric, value, _run_id(logger))
    return value


@hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name="config")
@sweep_job  # under -m: a failing job is recorded, the sweep goes on (pedpnp.runs.sweep)
def main(cfg: DictConfig) -> float:
    try:
        check_config(cfg)
    except ConfigError as err:
        log.error("config error: %s", err)
        sys.exit(2)
    try:
        return run(cfg)
    except KeyboardInterrupt:  # Ctrl-C outside fit and test (building, opening MLflow, ...)
        if _multirun():
            raise
        _exit_interrupted("before or after training (no step was lost)")
    except Exception as err:  # unmapped failures: one paragraph, status 1
        _exit_failed(err)


def _multirun() -> bool:
    try:
        return HydraConfig.get().mode == RunMode.MULTIRUN
    except ValueError:  # not under Hydra
        return False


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


#: What torch's CPU and CUDA allocators and oneDNN say when memory runs out.
_OOM_TEXT = ("out of memory", "can't allocate memory", "could not create a primitive")


def out_of_memory(err: BaseException) -> bool:
    """Whether ``err`` is memory exhaustion: a ``MemoryError``, torch's ``OutOfMemoryError``, or a
    ``RuntimeError`` whose text is one of the allocators' (oneDNN's "could not create a primitive"
    is how a failed CPU allocation inside a convolution reads)."""
    if isinstance(err, MemoryError | torch.OutOfMemoryError):
        return True
    return isinstance(err, RuntimeError) and any(t in str(err).lower() for t in _OOM_TEXT)


def _exit_failed(err: Exception) -> NoReturn:
    """``run failed: <type>: <message> (log: <file>)`` on stderr, one paragraph, and exit status 1
    (the traceback goes to the log file only). In a multirun (``-m``) the error is re-raised
    instead, so that a sweeper counts the job as failed and goes on."""
    cause = err.__cause__ if isinstance(err, InstantiationException) and err.__cause__ else err
    text = " ".join(str(cause).split())
    where = _log_file()
    line = f"run failed: {type(cause).__name__}: {text} (log: {where or 'none'})"
    if isinstance(cause, OSError) and cause.errno in DISK_FULL_ERRNOS:
        what, fix = "disk full", "free space there"
        if cause.errno == errno.EFBIG:
            what = "file too large"
            fix = "raise the file-size limit (ulimit -f) or write to a file system that allows it"
        line = (
            f"run failed: {what}: {text}; the checkpoints written before it are complete "
            f"(writes are atomic): {fix}, then run the same command plus resume=true "
            f"(log: {where or 'none'})"
        )
    elif out_of_memory(cause):
        line = (
            f"run failed: out of memory: {type(cause).__name__}: {text}; lower data.batch_size "
            "or the model's size (scale=, the backbone/model widths), or free memory, then run "
            f"the same command plus resume=true (log: {where or 'none'})"
        )
    record = log.makeRecord(log.name, logging.ERROR, __file__, 0, line, (), sys.exc_info())
    for handler in logging.getLogger().handlers:
        if isinstance(handler, logging.FileHandler):
            handler.handle(record)
    print(line, file=sys.stderr, flush=True)
    if _multirun():
        raise err
    sys.exit(1)


def cli() -> None:
    """Entry point: composition errors (unknown option, key or override) and what
    :func:`check_config` refuses exit with status 2 and one ``config error:`` line on stderr;
    then Hydra runs as usual."""
    global _RUN_DIR_EXISTED
    args = sys.argv[1:]
    if not any(a.startswith("-") for a in args):  # a single run (sweeps compose per job)
        check_single_run(args, run_dir=True)
        given = _given_run_dir(args)
        _RUN_DIR_EXISTED = given is not None and given.exists()
    elif all(a in ("-m", "--multirun") for a in args if a.startswith("-")):
        check_multirun([a for a in args if not a.startswith("-")])
    main()


def check_single_run(args: list[str], run_dir: bool = False) -> None:
    """Compose ``args`` and run :func:`check_config` (the same check ``main()`` runs), and with
    ``run_dir`` :func:`check_run_dir`: a composition error or what they refuse exits with status
    2 and one ``config error:`` line on stderr (``pedpnp.simulate`` uses it too)."""
    try:
        with initialize_config_dir(version_base="1.3", config_dir=str(CONF_DIR)):
            cfg = compose("config", overrides=args, return_hydra_config=True)
        check_config(cfg)
        if run_dir:
            check_run_dir(args)
    except (ConfigCompositionException, MissingConfigException, OverrideParseException) as err:
        exit_config_error(composition_message(err, args))
    except ConfigError as err:
        exit_config_error(str(err))


def _given_run_dir(args: list[str]) -> Path | None:
    """The folder of an explicit ``hydra.run.dir=<dir>`` override (the last one), else ``None``."""
    given = [a.split("=", 1)[1] for a in args if a.split("=", 1)[0].lstrip("+") == "hydra.run.dir"]
    if not given or not given[-1]:
        return None
    return Path(given[-1].strip("'\""))


def check_run_dir(args: list[str]) -> None:
    """An explicit ``hydra.run.dir=<dir>`` must be a folder this process can create and write in
    (else Hydra fails with a traceback when it sets up the run's log file): a temporary folder is
    made and removed in ``<dir>``, or in its nearest existing parent. Raises :class:`ConfigError`."""
    import tempfile

    from pedpnp.runs.schema import fail

    folder = _given_run_dir(args)
    if folder is None:
        return
    probe = folder
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    try:
        if not probe.is_dir():
            raise NotADirectoryError(f"{probe} is not a folder")
        Path(tempfile.mkdtemp(prefix=".pedpnp-probe-", dir=probe)).rmdir()
    except OSError as err:
        fail(
            "hydra.run.dir",
            str(folder),
            f"cannot create or write the run folder there ({type(err).__name__}: {err}); "
            "allowed: a folder this user can write in",
        )


def check_multirun(args: list[str]) -> None:
    """A multirun's composition errors exit 2 with one ``config error:`` line before its parent
    run or any job exists: the command line without its swept values (what Hydra composes
    first), then each swept value on top of it. (A swept value that composes but fails in its
    job is that job's failure: recorded, and the sweep goes on; :mod:`pedpnp.runs.sweep`.)"""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    try:
        parsed = OverridesParser.create().parse_overrides(args)
        fixed = [o.input_line for o in parsed if not o.is_sweep_override()]
        points: list[list[str]] = [[]]
        for o in parsed:  # Optuna's interval() sweeps are not enumerable; hydra.* is not swept
            if o.is_hydra_override() or not (o.is_choice_sweep() or o.is_range_sweep()):
                continue
            points += [[f"{o.get_key_element()}={v}"] for v in o.sweep_string_iterator()]
        for point in points:
            with initialize_config_dir(version_base="1.3", config_dir=str(CONF_DIR)):
                compose("config", overrides=fixed + point, return_hydra_config=True)
    except (ConfigCompositionException, MissingConfigException, OverrideParseException) as err:
        print(f"config error: {composition_message(err, args)}", file=sys.stderr)
        sys.exit(2)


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
