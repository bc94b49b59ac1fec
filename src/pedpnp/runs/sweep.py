"""A parent MLflow run per Hydra multirun, the experiment it lives in, and what a failing job does.

A Hydra multirun gets one parent run (created by :class:`MlflowSweepCallback` before any job
starts, which also creates the SQLite database and the experiment once, so parallel jobs never race
to create them); every job's run is tagged ``mlflow.parentRunId`` (:func:`pedpnp.runs.tags.run_tags`)
and nests under it in the UI.

A failing job does not stop the sweep (docs/reliability.md, "Sweeps"). The task function is
wrapped in :func:`sweep_job`: under ``-m`` it catches the job's failure, an exception or a
``sys.exit`` with one of the single-run exit statuses (2 config, 3 non-finite, 4 data, 1 else),
ends the job's MLflow run FAILED with the tags :data:`ERROR_TAG` and :data:`EXIT_TAG` (a job
that failed before opening its run gets a FAILED child run all the same), and returns NaN:
Hydra's basic sweeper stops at a FAILED job, not at a NaN (for Optuna, which refuses NaN, it
raises :class:`SweepJobError` instead: a FAIL trial). Every job leaves :data:`JOB_RECORD` in its
folder, written in the job's own process (joblib and submitit workers included). At the end of
the multirun :class:`MlflowSweepCallback` counts the records, tags the parent run
(``sweep.jobs``, ``sweep.failed``, ``sweep.finished``, also as metrics), ends it FAILED when a
job failed (else FINISHED), prints ``N of M jobs failed: ...`` and exits with the first failed
job's status. SIGTERM (status 143, pre-emption) and Ctrl-C still stop the whole sweep; the parent
is then ended at interpreter exit (FAILED; KILLED for Ctrl-C), as it is when Hydra stops the
multirun itself (a swept value that does not compose, Optuna over its ``max_failure_rate``).
"""

from __future__ import annotations

import atexit
import functools
import json
import logging
import math
import os
import signal
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf

from pedpnp.core.errors import in_chain
from pedpnp.core.io import atomic_write_json
from pedpnp.core.mlflow_store import open_client, store_lock
from pedpnp.runs.resume import OUT_DIR_TAG, RUN_RECORD
from pedpnp.runs.tags import PARENT_ENV, git_commit

log = logging.getLogger(__name__)

#: Tags of a failed job's run: the error (one line, ``<class>: <message>``) and the exit status
#: the same command would have had as a single run.
ERROR_TAG = "pedpnp.error"
EXIT_TAG = "pedpnp.exit_code"
#: Written into every sweep job's folder: job number, overrides, status, exit status, error, runs.
JOB_RECORD = "pedpnp_job.json"
#: The exit status of a run stopped by SIGTERM (``pedpnp.training.callbacks.SIGTERM_EXIT``): a
#: pre-empted sweep stops instead of going on to its next job.
SIGTERM_STATUS = 128 + signal.SIGTERM
#: Longest error tag kept (MLflow allows 8000 characters).
MAX_ERROR = 1000

#: How this process's sweep was stopped early, for the parent's status at exit ("KILLED": Ctrl-C).
_stopped: dict[str, str] = {}


def ensure_experiment(tracking_uri: str, name: str, artifact_location: str | None) -> str:
    """Create the store and the experiment if missing (idempotent, and safe when several processes
    do it at once: :func:`pedpnp.core.mlflow_store.store_lock`); returns the experiment id."""
    import mlflow

    with store_lock(tracking_uri):
        client = mlflow.MlflowClient(tracking_uri=tracking_uri)
        exp = client.get_experiment_by_name(name)
        if exp is not None:
            return exp.experiment_id
        try:
            return client.create_experiment(name, artifact_location=artifact_location)
        except mlflow.exceptions.MlflowException:  # created meanwhile (a store without the lock)
            return client.get_experiment_by_name(name).experiment_id


class SweepJobError(RuntimeError):
    """A sweep job's failure, already recorded (:func:`record_failure`), raised to the sweepers
    that count failed jobs themselves (:data:`FAILURE_COUNTING_SWEEPERS`)."""

    def __init__(self, error: str, status: int) -> None:
        super().__init__(f"{error} (exit status {status})")
        self.error, self.status = error, status


#: Sweepers that take a job's exception as one failed trial rather than stopping at once, and
#: cannot take a NaN: Optuna's (``Study.tell`` refuses NaN, and the sweeper's retry as FAIL then
#: raises). ``hydra.sweeper.max_failure_rate`` (default 0) says how many failures it bears.
FAILURE_COUNTING_SWEEPERS = ("hydra_plugins.hydra_optuna_sweeper.",)


#: ``pedpnp.train``'s exit status after Ctrl-C (SIGINT), the shell's 128 + 2.
INTERRUPT_EXIT = 130


def interrupted(err: BaseException) -> bool:
    """Whether ``err`` ends a Ctrl-C: a ``KeyboardInterrupt``, or a ``SystemExit`` raised while
    handling one (Lightning's graceful shutdown exits 1; ``pedpnp.train`` re-exits 130)."""
    return in_chain(err, KeyboardInterrupt, "__context__") is not None


def sweep_job(task: Callable[[DictConfig], Any]) -> Callable[[DictConfig], Any]:
    """Wrap a Hydra task function so that, under ``-m``, a failing job is recorded and the sweep
    goes on (module docstring); outside a multirun it is ``task`` unchanged. Apply it under
    ``@hydra.main``. A job's failure is a NaN return, for the Optuna sweeper a
    :class:`SweepJobError`; SIGTERM and Ctrl-C still stop the sweep."""

    @functools.wraps(task)
    def job(cfg: DictConfig) -> Any:
        if not _in_multirun():
            return task(cfg)
        try:
            return task(cfg)
        except KeyboardInterrupt:
            _stopped["status"] = "KILLED"
            raise
        except SystemExit as err:
            if interrupted(err):  # Ctrl-C (Lightning exits 1 after its graceful shutdown)
                _stopped["status"] = "KILLED"
                raise
            status = exit_status(err.code)
            if status == 0:
                return float("nan")
            record_failure(cfg, line := error_line(err), status)
            if status == SIGTERM_STATUS:  # pre-empted: stop here, resume=true continues the job
                _stopped["status"] = "FAILED"
                raise
            return _failed(line, status)
        except Exception as err:  # what the single run would report as `run failed`, status 1
            record_failure(cfg, line := error_line(err), 1)
            return _failed(line, 1)

    return job


def _failed(error: str, status: int) -> float:
    """What a failed job returns to its sweeper: NaN, or :class:`SweepJobError` raised."""
    from hydra.core.hydra_config import HydraConfig

    target = str(OmegaConf.select(HydraConfig.get(), "sweeper._target_", default=""))
    if target.startswith(FAILURE_COUNTING_SWEEPERS):
        raise SweepJobError(error, status)
    return float("nan")


def _in_multirun() -> bool:
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    return HydraConfig.initialized() and HydraConfig.get().mode == RunMode.MULTIRUN


def exit_status(code: Any) -> int:
    """The process exit status ``sys.exit(code)`` gives: ``None`` 0, an int itself, else 1."""
    if code is None:
        return 0
    return code if isinstance(code, int) else 1


def error_line(err: BaseException) -> str:
    """``<class>: <message>`` on one line. For a ``sys.exit`` the error it was raised while
    handling (the CLI exits inside its ``except`` blocks); Hydra's instantiation errors give their
    cause."""
    from hydra.errors import InstantiationException

    if isinstance(err, SystemExit):
        inner = err.__cause__ or err.__context__
        if inner is None:
            return f"SystemExit: exit status {exit_status(err.code)}"
        err = inner
    if isinstance(err, InstantiationException) and err.__cause__ is not None:
        err = err.__cause__
    text = " ".join(f"{type(err).__name__}: {err}".split())
    return text if len(text) <= MAX_ERROR else text[: MAX_ERROR - 1] + "…"


def record_failure(cfg: DictConfig, error: str, status: int) -> None:
    """A failed sweep job: its MLflow run (the one it opened, else a new child of the sweep's
    parent) ends FAILED with the error and exit status as tags, and :data:`JOB_RECORD` says so.
    MLflow being unavailable is a warning only: the record is written either way."""
    from hydra.core.hydra_config import HydraConfig

    hc = HydraConfig.get()
    job_dir = Path(hc.runtime.output_dir)
    run_id = _run_of(cfg, job_dir)
    try:
        run_id = _fail_run(cfg, run_id, job_dir, error, status)
    except Exception as err:  # never hide the job's own error
        log.warning("could not mark the job's MLflow run FAILED: %s: %s", type(err).__name__, err)
    _write_record(job_dir, "FAILED", exit_code=status, error=error, run_id=run_id)
    log.error(
        "job #%s (%s) failed with exit status %d: %s; the sweep goes on",
        hc.job.num,
        " ".join(hc.overrides.task),
        status,
        error,
    )


def _run_of(cfg: DictConfig, job_dir: Path) -> str | None:
    """The job's MLflow run id from its run record (a resumed run's folder is ``paths.output_dir``)."""
    folders = [job_dir]
    out = OmegaConf.select(cfg, "paths.output_dir", default=None, throw_on_resolution_failure=False)
    if out:
        folders.insert(0, Path(str(out)))
    for folder in folders:
        try:
            run_id = json.loads((folder / RUN_RECORD).read_text()).get("run_id")
        except (OSError, ValueError, AttributeError):
            continue
        if run_id:
            return str(run_id)
    return None


def _fail_run(
    cfg: DictConfig, run_id: str | None, job_dir: Path, error: str, status: int
) -> str | None:
    """Tag and end the job's run FAILED (creating it when the job failed before opening one);
    returns its id. Jobs without an MLflow logger (``logger=csv``, ``~logger``) have no run."""

    from pedpnp.runs.tags import run_name, run_tags

    logger = cfg.get("logger")
    uri = logger.get("tracking_uri") if logger is not None else None
    if not uri:
        return run_id
    client = open_client(str(uri))
    if run_id is None:
        exp_id = ensure_experiment(
            str(uri), str(cfg.experiment_name), logger.get("artifact_location")
        )
        folder = str(job_dir.resolve())
        found = client.search_runs(
            [exp_id], filter_string=f"tags.`{OUT_DIR_TAG}` = '{folder}'", max_results=1
        )
        if found:
            run_id = found[0].info.run_id
        else:  # failed before its run was opened (a config error): a FAILED child all the same
            tags = {OUT_DIR_TAG: folder, "mlflow.parentRunId": os.environ.get(PARENT_ENV, "")}
            try:
                tags.update(run_tags(cfg))
                name = run_name(cfg)
            except Exception:  # the config is what failed: keep what is known
                name = "failed job"
            tags = {k: v for k, v in tags.items() if v}
            run_id = client.create_run(exp_id, run_name=name, tags=tags).info.run_id
    client.set_tag(run_id, ERROR_TAG, error)
    client.set_tag(run_id, EXIT_TAG, str(status))
    client.set_terminated(run_id, "FAILED")
    return run_id


def _write_record(job_dir: Path, state: str, **fields: Any) -> None:
    from hydra.core.hydra_config import HydraConfig

    hc = HydraConfig.get()
    record = {
        "job": int(hc.job.num),
        "overrides": list(hc.overrides.task),
        "status": state,
        "parent_run_id": os.environ.get(PARENT_ENV),
        **fields,
    }
    value = record.get("value")
    if isinstance(value, float) and not math.isfinite(value):
        record["value"] = None
    try:
        atomic_write_json(job_dir / JOB_RECORD, record)
    except (OSError, TypeError, ValueError) as err:
        log.warning("could not write %s: %s", job_dir / JOB_RECORD, err)


def read_records(sweep_dir: Path, parent_run_id: str | None) -> list[dict[str, Any]]:
    """The job records under ``sweep_dir`` that belong to ``parent_run_id``'s sweep, by job number
    (a reused ``hydra.sweep.dir`` may hold older sweeps' jobs)."""
    records = {}
    for path in sorted(Path(sweep_dir).rglob(JOB_RECORD)):
        try:
            record = json.loads(path.read_text())
        except (OSError, ValueError):
            continue
        if record.get("parent_run_id") == parent_run_id:
            records[int(record.get("job", -1))] = record
    return [records[k] for k in sorted(records)]


def summary(records: list[dict[str, Any]], common: list[str]) -> tuple[str, int]:
    """``(line, exit status)``: ``N of M jobs failed: #<job> <its overrides> (exit <status>); ...``
    without the overrides every job shares (``common``, the command line's, and those in every
    record), and the first failed job's exit status (0 when none failed, 1 when it is unknown)."""
    failed = [r for r in records if r.get("status") == "FAILED"]
    if not failed:
        return f"{len(records)} of {len(records)} jobs finished", 0
    shared = set(common)
    if len(records) > 1:
        shared |= set.intersection(*(set(r.get("overrides", [])) for r in records))
    parts = []
    for r in failed:
        own = [o for o in r.get("overrides", []) if o not in shared] or r.get("overrides", [])
        parts.append(f"#{r.get('job')} {' '.join(own)} (exit {r.get('exit_code')})")
    status = failed[0].get("exit_code") or 1
    return f"{len(failed)} of {len(records)} jobs failed: {'; '.join(parts)}", int(status)


class MlflowSweepCallback(Callback):
    """Hydra callback: a parent MLflow run around a multirun; jobs nest under it, each job leaves
    :data:`JOB_RECORD`, and the parent ends with their counts (module docstring). Holds only
    picklable state: the joblib launcher ships it to its workers."""

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        from hydra.core.hydra_config import HydraConfig

        HydraConfig.instance().set_config(config)  # not yet set when multirun starts
        self._overrides = list(config.hydra.overrides.task)
        self._sweep_dir = str(config.hydra.sweep.dir)
        self._uri = self._run_id = None
        self._active = True  # the counts, summary and exit status need no MLflow
        _stopped.clear()
        atexit.register(self._stopped_early)  # Hydra never calls on_multirun_end after a raise
        logger = config.get("logger")
        if logger is None or not logger.get("tracking_uri"):  # logger=csv, ~logger: no MLflow
            return
        try:
            self._open_parent(config, OmegaConf.to_container(logger, resolve=True))
        except Exception as err:  # the jobs' own runs say the same (or log offline)
            log.warning("no MLflow parent run for this sweep: %s: %s", type(err).__name__, err)

    def _open_parent(self, config: DictConfig, logger: dict[str, Any]) -> None:

        uri, name = logger["tracking_uri"], logger["experiment_name"]
        exp_id = ensure_experiment(uri, name, logger.get("artifact_location"))
        client = open_client(uri)
        overrides = self._overrides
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
        self._uri, self._run_id = uri, run.info.run_id
        log.info("MLflow parent run %s for this sweep (experiment %s)", run.info.run_id, name)

    def on_job_end(self, config: DictConfig, job_return: Any, **kwargs: Any) -> None:
        """The job's record (in the job's process): FINISHED, or FAILED for an exception that
        reached Hydra (a task function without :func:`sweep_job`); a failure
        :func:`sweep_job` recorded stays recorded."""
        from hydra.core.utils import JobStatus

        if not _in_multirun():
            return
        from hydra.core.hydra_config import HydraConfig

        job_dir = Path(HydraConfig.get().runtime.output_dir)
        if job_return.status == JobStatus.FAILED:
            if not isinstance(job_return._return_value, SweepJobError):  # else recorded
                record_failure(config, error_line(job_return._return_value), 1)
            return
        try:
            old = json.loads((job_dir / JOB_RECORD).read_text())
        except (OSError, ValueError):
            old = {}
        if old.get("status") == "FAILED" and old.get("parent_run_id") == os.environ.get(PARENT_ENV):
            return  # recorded by sweep_job, which returned NaN for it
        value = job_return._return_value
        value = float(value) if isinstance(value, (int, float)) else None
        _write_record(
            job_dir, "FINISHED", exit_code=0, value=value, run_id=_run_of(config, job_dir)
        )

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        if not getattr(self, "_active", False):
            return
        line, status = self._end(stopped=False)
        if status:
            print(line, file=sys.stderr, flush=True)
            sys.exit(status)
        log.info("%s", line)

    def _end(self, stopped: bool) -> tuple[str, int]:
        """Count the job records, tag and end the parent run; returns :func:`summary`'s pair."""
        run_id, self._run_id, self._active = self._run_id, None, False
        atexit.unregister(self._stopped_early)
        os.environ.pop(PARENT_ENV, None)
        records = read_records(Path(self._sweep_dir), run_id)
        line, status = summary(records, self._overrides)
        if stopped:
            line = f"sweep stopped before its end; so far {line}"
        if run_id is not None:
            failed = sum(r.get("status") == "FAILED" for r in records)
            final = (
                _stopped.get("status", "FAILED") if stopped else "FAILED" if failed else "FINISHED"
            )
            counts = {"sweep.jobs": len(records), "sweep.failed": failed}
            counts["sweep.finished"] = len(records) - failed
            self._end_parent(run_id, final, counts, line)
        return line, status

    def _end_parent(self, run_id: str, final: str, counts: dict[str, int], line: str) -> None:

        try:
            client = open_client(self._uri)
            for key, value in counts.items():
                client.set_tag(run_id, key, str(value))
                client.log_metric(run_id, key, value)
            client.set_tag(run_id, "sweep.summary", line[:MAX_ERROR])
            client.set_terminated(run_id, final)
        except Exception as err:  # the exit status and the summary still come
            log.warning(
                "could not end the sweep's parent run %s: %s: %s", run_id, type(err).__name__, err
            )

    def _stopped_early(self) -> None:
        """At interpreter exit: the multirun ended without :meth:`on_multirun_end` (Ctrl-C,
        SIGTERM, a sweep value Hydra could not compose); the parent ends FAILED (Ctrl-C: KILLED)."""
        if getattr(self, "_active", False):
            line, _ = self._end(stopped=True)
            print(line, file=sys.stderr, flush=True)
