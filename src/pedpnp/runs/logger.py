"""Lightning's MLflow logger that keeps training when the store is down, and its offline log.

:class:`ResilientMLFlowLogger` is ``conf/logger/mlflow.yaml``'s ``_target_``; what it could not
send is in ``<run dir>/mlflow_offline.jsonl``, which :func:`import_offline` (the command
``pedpnp-mlflow-import``, :mod:`pedpnp.cli.mlflow_import`) logs into MLflow later.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import os
import sqlite3
from pathlib import Path
from typing import Any

from lightning.pytorch.loggers import MLFlowLogger
from lightning.pytorch.loggers.logger import rank_zero_experiment

from pedpnp.core.mlflow_store import open_client, store_lock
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


#: The longest param value Lightning's ``MLFlowLogger.log_hyperparams`` keeps (it cuts the rest
#: without a word).
PARAM_CHARS = 250
#: What a shortened param value ends with: the whole value is in the run's ``config.yaml`` artifact.
LONG_PARAM_SUFFIX = " ... (whole value: config.yaml artifact)"


def param_values(
    params: dict[str, Any], limit: int = PARAM_CHARS
) -> tuple[dict[str, Any], list[str]]:
    """``(params to log, the keys shortened)``: a value whose text is longer than ``limit`` is
    cut to ``limit`` characters ending in :data:`LONG_PARAM_SUFFIX`, so MLflow's param says it
    is cut and where the whole value is; the others are unchanged."""
    out: dict[str, Any] = {}
    long: list[str] = []
    for key, value in params.items():
        text = str(value)
        if len(text) > limit:
            out[key] = text[: limit - len(LONG_PARAM_SUFFIX)] + LONG_PARAM_SUFFIX
            long.append(key)
        else:
            out[key] = value
    return out, sorted(long)


class ResilientMLFlowLogger(MLFlowLogger):
    """Lightning's ``MLFlowLogger`` that keeps training when the tracking store is unreachable or
    locked: the failing call is retried once, then the logger goes offline for the rest of the
    run with one warning, and every later metric, param, tag, status and figure goes to
    ``fallback_dir/mlflow_offline.jsonl`` (figures beside it). ``pedpnp-mlflow-import <fallback_dir>``
    puts them into MLflow later (into the same run when it exists)."""

    def __init__(
        self,
        *args: Any,
        fallback_dir: str | os.PathLike[str],
        offline: bool = False,
        **kwargs: Any,
    ) -> None:
        self.fallback_dir = Path(fallback_dir)
        self.offline = False
        self._finish_held = False
        self._newline_checked = False
        try:
            with store_lock(kwargs.get("tracking_uri")):  # a new store is migrated here
                super().__init__(*args, **kwargs)
        except store_errors() as err:  # MLflow 3 opens the store here (its last statement)
            self._mlflow_client = None
            self.go_offline("connecting to the store", err)
        if offline and not self.offline:
            self.continue_offline()

    @property
    def offline_log(self) -> Path:
        return self.fallback_dir / OFFLINE_LOG

    @property
    @rank_zero_experiment
    def experiment(self) -> Any:
        if not self.offline and not self._initialized:
            try:  # opens the store, the experiment (created under the lock), the run
                with store_lock(self._tracking_uri):
                    MLFlowLogger.experiment.fget(self)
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
        self._write_head()

    def continue_offline(self) -> None:
        """Log offline from the start: a resumed run that started while MLflow was unreachable
        (it has no MLflow run yet) appends to its offline log, so that one import brings in the
        whole run."""
        if self.offline:
            return
        self.offline = True
        log.warning(
            "this run started while MLflow was unreachable and has no MLflow run yet: it goes on "
            "logging to %s; import it with: %s %s",
            self.offline_log,
            IMPORT_COMMAND,
            self.fallback_dir,
        )
        self._write_head()

    def _write_head(self) -> None:
        """The ``run`` entry that opens each process's part of the offline log."""
        import time

        self._write(
            {
                "kind": "run",
                "run_id": self._run_id,
                "experiment": self._experiment_name,
                "tracking_uri": self._tracking_uri,
                "artifact_location": self._artifact_location,
                "run_name": self._run_name,
                "tags": {k: str(v) for k, v in (self.tags or {}).items()},
                "time": int(time.time() * 1000),
                "pid": os.getpid(),
            }
        )

    def _write(self, entry: dict[str, Any]) -> None:
        import json

        self.fallback_dir.mkdir(parents=True, exist_ok=True)
        with open(self.offline_log, "a") as fh:
            if not self._newline_checked:  # a killed writer may have left half a line
                self._newline_checked = True
                if fh.tell() > 0 and not _ends_with_newline(self.offline_log):
                    fh.write("\n")
            fh.write(json.dumps(entry, default=str) + "\n")

    def _rel(self, path: str | os.PathLike[str]) -> str | None:
        """``path`` relative to the run folder when it is inside it (the import finds it there
        when the folder was moved), else ``None``."""
        try:
            return str(Path(path).resolve().relative_to(self.fallback_dir.resolve()))
        except ValueError:
            return None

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
            self._write(
                {"kind": "artifact", "path": str(Path(args[1]).resolve()), "rel": self._rel(args[1]),
                 "artifact_path": where}
            )  # fmt: skip
        elif name == "log_artifacts":  # a folder, often a temporary one: copied beside the log
            import shutil

            where = args[2] if len(args) > 2 else kwargs.get("artifact_path")
            copy = self.fallback_dir / "mlflow_offline" / (where or "")
            shutil.copytree(args[1], copy, dirs_exist_ok=True)
            self._write(
                {"kind": "artifacts", "path": str(copy.resolve()), "rel": self._rel(copy),
                 "artifact_path": where}
            )  # fmt: skip
        elif name == "log_figure":
            fig, where = args[1], Path(args[2])
            path = self.fallback_dir / "mlflow_offline" / where
            path.parent.mkdir(parents=True, exist_ok=True)
            fig.savefig(path)
            self._write(
                {"kind": "artifact", "path": str(path.resolve()), "rel": self._rel(path),
                 "artifact_path": str(where.parent)}
            )  # fmt: skip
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

    def hold_finish(self) -> None:
        """From now on a successful :meth:`finalize` (Lightning calls it at the end of ``fit``
        and of ``test``) logs the checkpoints but leaves the run RUNNING, until :meth:`finish`:
        ``pedpnp.train`` calls that once the test metrics, ``model.ckpt`` and ``metrics.json``
        are written, so a run killed before then is never FINISHED (``resume=true`` continues
        it). A failed or killed status is still set at once."""
        self._finish_held = True

    def finish(self) -> None:
        """End the run FINISHED (after :meth:`hold_finish`)."""
        self._finish_held = False
        self.finalize("success")

    def finalize(self, status: str = "success") -> None:
        if self._finish_held and status in ("success", "finished", "FINISHED"):
            if self._checkpoint_callback is not None and (self._initialized or self.offline):
                try:
                    self._scan_and_log_checkpoints(self._checkpoint_callback)
                except OSError as err:  # a checkpoint removed meanwhile
                    log.warning("could not list the checkpoints: %s", err)
            return
        if self.offline:
            if self._checkpoint_callback is not None:  # what MLflow gets online (log_model)
                try:
                    self._scan_and_log_checkpoints(self._checkpoint_callback)
                except OSError as err:  # a checkpoint removed meanwhile: the import warns
                    log.warning("offline log: could not list the checkpoints: %s", err)
            mapped = {"success": "FINISHED", "finished": "FINISHED", "failed": "FAILED"}
            self._write({"kind": "status", "status": mapped.get(status, status)})
            return
        try:
            super().finalize(status)
        except store_errors() as err:
            self.go_offline("finishing the run", err)
            self.finalize(status)


def _ends_with_newline(path: Path) -> bool:
    with open(path, "rb") as fh:
        fh.seek(-1, os.SEEK_END)
        return fh.read(1) == b"\n"


#: Tag of the MLflow run an offline log was imported into: the log's id (a second import finds
#: the same run, also for a run that never had an MLflow run id).
OFFLINE_LOG_TAG = "pedpnp.offline_log"


@dataclasses.dataclass
class ImportSummary:
    """What :func:`import_offline_log` did."""

    run_id: str
    created: bool  # a new MLflow run (the log's run was not in the store)
    metrics: int  # metric values logged
    metrics_present: int  # metric values the run already held (an earlier import)
    params: int
    artifacts: int  # files and folders uploaded
    missing: list[str]  # artifacts the log names that are gone
    skipped_lines: list[int]  # unreadable lines (a truncated last line)
    status: str | None  # the status set; None: the run is still going (left RUNNING)


def read_offline_log(path: str | os.PathLike[str]) -> tuple[list[dict[str, Any]], list[int]]:
    """The entries of an offline log and the numbers of the lines that are not JSON entries: a
    truncated last line (a kill while writing) is skipped with a warning, as is any other
    unreadable line (the next process starts a new line after a torn one)."""
    import json

    path = Path(path)
    lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    last = max((n for n, line in enumerate(lines, 1) if line.strip()), default=0)
    entries, skipped = [], []
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            entry = json.loads(line)
            if not isinstance(entry, dict) or "kind" not in entry:
                raise ValueError("not an offline-log entry")
        except ValueError as err:
            what = "truncated last line" if n == last else "unreadable line"
            log.warning("%s:%d: %s skipped (%s); importing the rest", path, n, what, err)
            skipped.append(n)
            continue
        entries.append(entry)
    return entries, skipped


def _artifact_location(uri: str, head: dict[str, Any]) -> str | None:
    """Where a new experiment keeps artifacts: the run's own location when importing into its
    store, else ``mlartifacts/`` beside a SQLite database (``conf/logger/mlflow.yaml``'s layout;
    never MLflow's default, ``./mlruns`` of the current folder)."""
    if uri == head.get("tracking_uri") and head.get("artifact_location"):
        return str(head["artifact_location"])
    if uri.startswith("sqlite:///"):
        return str(Path(uri[len("sqlite:///") :]).parent / "mlartifacts")
    return None


def _existing_run(client: Any, run_id: str | None) -> str | None:
    from mlflow.exceptions import MlflowException

    if not run_id:
        return None
    try:
        return client.get_run(run_id).info.run_id
    except MlflowException:  # not in this store
        return None


def import_offline(folder: str | os.PathLike[str], tracking_uri: str | None = None) -> str:
    """:func:`import_offline_log`; returns the MLflow run id."""
    return import_offline_log(folder, tracking_uri).run_id


def import_offline_log(
    folder: str | os.PathLike[str], tracking_uri: str | None = None
) -> ImportSummary:
    """Log ``folder/mlflow_offline.jsonl`` (or the log file ``folder``) into MLflow: metrics,
    params, tags, artifacts (the checkpoints, ``config.yaml``, figures) and the final status.

    The run is the log's own when it is in the store, else the run an earlier import created
    (tagged :data:`OFFLINE_LOG_TAG`), else a new run of its experiment. Idempotent: metric values
    the run already holds (same key, step, timestamp, value) and params it has are not logged
    again, tags and artifacts are overwritten with the same content. A truncated last line is
    skipped with a warning. The run folder's record (``pedpnp_run.json``) gets the run id when it
    had none, so that ``resume=true`` continues this MLflow run from then on."""

    from pedpnp.core.io import stable_hash
    from pedpnp.runs.resume import RunLock, _alive

    path = Path(folder)
    path = path / OFFLINE_LOG if path.is_dir() else path
    entries, skipped = read_offline_log(path)  # OSError for a missing folder or log
    heads = [e for e in entries if e["kind"] == "run"]
    if not heads:
        raise ValueError(f"{path}: no 'run' entry; not a pedpnp offline MLflow log")
    head = heads[0]
    log_id = stable_hash(head, length=16)
    uri = tracking_uri or head["tracking_uri"]
    client = open_client(uri)
    run_id, created = _target_run(client, uri, heads, log_id)
    metrics, present = _import_metrics(client, run_id, entries)
    params = _import_params_and_tags(client, run_id, entries, {OFFLINE_LOG_TAG: log_id})
    uploaded, missing = _import_artifacts(client, run_id, entries, path)
    lock = RunLock(path.parent)
    status = _final_status(entries, lock, _alive)
    if status is None:
        log.warning(
            "%s: the run is still going (%s is held): imported what is there, the MLflow run "
            "stays RUNNING; import again when it ends",
            path,
            lock.path,
        )
    else:
        client.set_terminated(run_id, status)
    if path.name == OFFLINE_LOG and uri == head.get("tracking_uri"):
        _record_run_id(path.parent, head, run_id)
    return ImportSummary(
        run_id, created, metrics, present, params, uploaded, missing, skipped, status
    )


def _target_run(
    client: Any, uri: str, heads: list[dict[str, Any]], log_id: str
) -> tuple[str, bool]:
    """``(run id, created)``: the log's own run when the store has it, else the run an earlier
    import of this log created, else a new one."""
    run_id = next((r for h in heads if (r := _existing_run(client, h.get("run_id")))), None)
    if run_id is not None:
        return run_id, False
    head = heads[0]
    exp_id = ensure_experiment(uri, head["experiment"], _artifact_location(uri, head))
    found = client.search_runs(
        [exp_id], filter_string=f"tags.`{OFFLINE_LOG_TAG}` = '{log_id}'", max_results=1
    )
    if found:
        return found[0].info.run_id, False
    tags = dict(head.get("tags") or {})
    if head.get("run_name"):
        tags["mlflow.runName"] = head["run_name"]
    tags[OFFLINE_LOG_TAG] = log_id
    return client.create_run(exp_id, tags=tags).info.run_id, True


def _import_metrics(client: Any, run_id: str, entries: list[dict[str, Any]]) -> tuple[int, int]:
    """Log the metric values the run lacks; ``(logged, already there)``."""
    import math

    from mlflow.entities import Metric

    def ident(key: str, step: int, timestamp: int, value: float) -> tuple[Any, ...]:
        return key, int(step), int(timestamp), "nan" if math.isnan(value) else value

    seen = set()
    for key in sorted({e["key"] for e in entries if e["kind"] == "metric"}):
        for m in client.get_metric_history(run_id, key):
            seen.add(ident(key, m.step, m.timestamp, float(m.value)))
    metrics, present = [], 0
    for e in entries:
        if e["kind"] != "metric":
            continue
        m = Metric(e["key"], float(e["value"]), int(e["timestamp"]), int(e["step"]))
        key = ident(m.key, m.step, m.timestamp, m.value)
        if key in seen:
            present += 1
            continue
        seen.add(key)
        metrics.append(m)
    for i in range(0, len(metrics), 1000):
        client.log_batch(run_id, metrics=metrics[i : i + 1000])
    return len(metrics), present


def _import_params_and_tags(
    client: Any, run_id: str, entries: list[dict[str, Any]], tags: dict[str, str]
) -> int:
    """Log the params the run lacks (MLflow refuses to change one) and set every tag; returns
    the number of params logged."""
    from mlflow.entities import Param, RunTag

    params: dict[str, str] = {}
    tags = dict(tags)
    for e in entries:
        params.update(e.get("params", {}) if e["kind"] == "params" else {})
        tags.update(e.get("tags", {}) if e["kind"] == "tags" else {})
    existing = client.get_run(run_id).data.params
    plist = [Param(k, str(v)[:6000]) for k, v in params.items() if k not in existing]
    for i in range(0, len(plist), 100):
        client.log_batch(run_id, params=plist[i : i + 100])
    client.log_batch(run_id, tags=[RunTag(k, str(v)) for k, v in tags.items()])
    return len(plist)


def _import_artifacts(
    client: Any, run_id: str, entries: list[dict[str, Any]], log_path: Path
) -> tuple[int, list[str]]:
    """Upload the files and folders the log names, each once (a path named again, such as
    ``last.ckpt``, is uploaded as it is now); ``(uploaded, the ones that are gone)``."""
    uploads: dict[tuple[str, str, str | None], None] = {}
    missing: list[str] = []
    for e in entries:
        if e["kind"] not in ("artifact", "artifacts"):
            continue
        where = Path(e["path"])
        if not where.exists() and e.get("rel"):
            where = log_path.parent / e["rel"]  # the run folder was moved
        if where.exists():
            uploads[(e["kind"], str(where), e.get("artifact_path") or None)] = None
        elif e["path"] not in missing:
            missing.append(e["path"])
    for kind, where, artifact_path in uploads:
        if kind == "artifact":
            client.log_artifact(run_id, where, artifact_path)
        else:
            client.log_artifacts(run_id, where, artifact_path)
    for gone in missing:
        log.warning("%s: artifact %s is gone; not uploaded", log_path, gone)
    return len(uploads), missing


def _record_run_id(folder: Path, head: dict[str, Any], run_id: str) -> None:
    """Give the folder's run record the imported run id when it has none (and is this run's)."""
    from pedpnp.runs.resume import CONFIG_HASH_TAG, read_record, update_record

    record = read_record(folder)
    if (
        record is not None
        and not record.get("run_id")
        and record.get("config_hash") == (head.get("tags") or {}).get(CONFIG_HASH_TAG)
    ):
        update_record(folder, run_id=run_id, mlflow_offline=False)


def _final_status(entries: list[dict[str, Any]], lock: Any, alive: Any) -> str | None:
    """The status the imported run ends with: the last one logged after the last process's
    ``run`` entry; ``None`` while a live process holds the folder's lock (still training); else
    ``KILLED`` (the last process died without ending the run: SIGKILL, OOM; ``resume=true``
    continues it)."""
    last_head = max(i for i, e in enumerate(entries) if e["kind"] == "run")
    statuses = [e["status"] for e in entries[last_head:] if e["kind"] == "status"]
    if statuses:
        return str(statuses[-1])
    owner = lock.read()
    if owner and alive(owner):
        return None
    log.warning(
        "the offline log ends without the run's status (its process was killed?): the MLflow "
        "run is marked KILLED; resume=true continues it"
    )
    return "KILLED"
