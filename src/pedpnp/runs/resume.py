"""``resume=true``: find the run of the same config and its output folder; the run record; the lock.

A run is found by the hash of its resolved config (:func:`config_hash`), recorded in the output
folder (:data:`RUN_RECORD`, written at the start of every run, MLflow or not) and as an MLflow tag
(:data:`CONFIG_HASH_TAG`). The record names the config hash, the folder, the resume checkpoint
(``last.ckpt``), the MLflow run id (``null`` while the run is offline: it started while MLflow was
unreachable) and the status (``running``, ``failed``, ``finished``), so a folder alone is enough to
resume its run. :class:`RunLock` (:data:`RUN_LOCK`) keeps a second live process out of a folder.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import logging
import os
import socket
import time
from collections.abc import Collection, Iterator
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from pedpnp.core.io import atomic_write_text, stable_hash
from pedpnp.core.mlflow_store import open_client

log = logging.getLogger(__name__)

#: Tags that let ``resume=true`` find a run: the resolved config's hash and the run's output folder.
CONFIG_HASH_TAG = "pedpnp.config_hash"
OUT_DIR_TAG = "pedpnp.out_dir"
#: Written into the output folder at the start of every run (resume without MLflow).
RUN_RECORD = "pedpnp_run.json"
#: Held (created exclusively, holding the owner's PID) while a process trains in the folder.
RUN_LOCK = "pedpnp_run.lock"
#: The run record's ``status`` once ``model.ckpt`` and ``metrics.json`` (``test=false``: no
#: ``metrics.json``, the record's ``tested`` is false) are written.
FINISHED = "finished"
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


# --------------------------------------------------------------------------- the run record


def read_record(folder: str | os.PathLike[str]) -> dict[str, Any] | None:
    """``folder``'s :data:`RUN_RECORD`, ``None`` when it is missing or unreadable."""
    try:
        info = json.loads((Path(folder) / RUN_RECORD).read_text())
    except (OSError, ValueError):
        return None
    return info if isinstance(info, dict) else None


def write_record(folder: str | os.PathLike[str], record: dict[str, Any]) -> dict[str, Any]:
    """Replace ``folder``'s run record with ``record`` (atomically); returns it."""
    atomic_write_text(Path(folder) / RUN_RECORD, json.dumps(record, indent=1, default=str) + "\n")
    return record


def update_record(folder: str | os.PathLike[str], **fields: Any) -> dict[str, Any] | None:
    """Set ``fields`` in ``folder``'s run record (read afresh, written atomically); ``None`` and
    nothing written when the folder has no record."""
    record = read_record(folder)
    if record is None:
        return None
    record.update(fields, updated=time.time())
    return write_record(folder, record)


def is_finished(folder: str | os.PathLike[str], record: dict[str, Any] | None) -> bool:
    """Whether the run in ``folder`` ran to the end: ``model.ckpt`` and ``metrics.json`` are
    there (``metrics.json`` only if the record does not say ``tested: false``, a ``test=false``
    run) and the record says ``finished`` (a record written before records had a status:
    ``metrics.json`` is newer than the resume checkpoint)."""
    folder = Path(folder)
    metrics, model = folder / "metrics.json", folder / "model.ckpt"
    if record is not None and record.get("tested") is False:
        return model.is_file() and record.get("status") == FINISHED
    if record is None or not (metrics.is_file() and model.is_file()):
        return False
    if "status" in record:
        return record["status"] == FINISHED
    last = Path(record.get("checkpoint") or folder / "checkpoints" / "last.ckpt")
    return not last.is_file() or metrics.stat().st_mtime >= last.stat().st_mtime


# --------------------------------------------------------------------------- finding the run


def _started(record: dict[str, Any], folder: Path) -> float:
    started = record.get("started")
    if isinstance(started, int | float):
        return float(started)
    try:  # a record written before records had a start time
        return (folder / RUN_RECORD).stat().st_mtime
    except OSError:
        return 0.0


def _newest_sibling(cfg_hash: str, out_dir: Path) -> tuple[str | None, Path, float] | None:
    """The newest folder beside ``out_dir`` (``outputs/<time>/`` has its runs as siblings) whose
    record holds ``cfg_hash``: ``(run_id or None, folder, start time)``."""
    best = None
    try:
        siblings = [p for p in out_dir.parent.iterdir() if p.is_dir() and p != out_dir]
    except OSError:
        return None
    for folder in siblings:
        record = read_record(folder)
        if record is None or record.get("config_hash") != cfg_hash:
            continue
        started = _started(record, folder)
        if best is None or started > best[2]:
            best = (record.get("run_id") or None, folder, started)
    return best


def find_resume(
    cfg_hash: str, out_dir: Path, tracking_uri: str, experiment_name: str
) -> tuple[str | None, Path]:
    """``(run_id, out_dir)`` of the newest run of this config. The run recorded in ``out_dir``
    itself comes first (a fixed ``hydra.run.dir``, as DVC uses; needs no MLflow); else the newer of
    the newest MLflow run of the experiment tagged with ``cfg_hash`` and the newest folder beside
    ``out_dir`` recording it (``outputs/<time>/``: a run that started while MLflow was
    unreachable is only there). ``run_id`` is ``None`` for a run that never reached MLflow.
    Raises :class:`ResumeError` when there is none."""
    out_dir = Path(out_dir)
    record = read_record(out_dir)
    if record is not None and record.get("config_hash") == cfg_hash:
        return (str(record["run_id"]) if record.get("run_id") else None), out_dir
    sibling = _newest_sibling(cfg_hash, out_dir)

    try:
        client = open_client(tracking_uri)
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
        if sibling is not None:
            log.warning(
                "resume=true: cannot search MLflow at %s (%s); resuming the run recorded in %s",
                tracking_uri,
                type(err).__name__,
                sibling[1],
            )
            return sibling[0], sibling[1]
        raise ResumeError(
            f"resume=true: cannot search MLflow at {tracking_uri} ({type(err).__name__}: {err}) "
            f"and {out_dir / RUN_RECORD} does not record this config; rerun with "
            "hydra.run.dir=<the run's output folder> resume=true"
        ) from err
    if runs and (sibling is None or runs[0].info.start_time / 1000 >= sibling[2]):
        run = runs[0]
        where = run.data.tags.get(OUT_DIR_TAG)
        if not where:
            raise ResumeError(f"resume=true: run {run.info.run_id} has no {OUT_DIR_TAG} tag")
        return run.info.run_id, Path(where)
    if sibling is not None:
        return sibling[0], sibling[1]
    raise ResumeError(
        f"resume=true: no run of this config (hash {cfg_hash}) in experiment "
        f"{experiment_name!r} at {tracking_uri} or in {out_dir}; start it without resume=true"
    )


# --------------------------------------------------------------------------- resume=auto


@functools.cache
def code_hash() -> str:
    """Short sha256 of the installed pedpnp package's files (sources and package data, no
    bytecode): ``resume=auto`` continues only a run made by the same code."""
    import pedpnp

    root = Path(pedpnp.__file__).resolve().parent
    digest = hashlib.sha256()
    for path in sorted(root.rglob("*")):
        if path.is_file() and "__pycache__" not in path.parts and path.suffix != ".pyc":
            digest.update(str(path.relative_to(root)).encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()[:16]


#: What ``resume=auto`` does with a run folder (:func:`auto_plan`).
FRESH, RESUME, DONE, REPLACE = "fresh", "resume", "finished", "replace"


def others(folder: str | os.PathLike[str], own: Collection[str] = ()) -> list[str]:
    """The names in ``folder`` other than ``own`` (what this process made there: Hydra's
    ``.hydra/`` and log file) and the lock, sorted; ``[]`` for a missing folder."""
    own = {*own, RUN_LOCK}
    try:
        return sorted(p.name for p in Path(folder).iterdir() if p.name not in own)
    except OSError:  # no folder yet
        return []


def auto_plan(
    folder: str | os.PathLike[str],
    record: dict[str, Any] | None,
    cfg_hash: str,
    code: str,
    own: Collection[str] = (),
) -> tuple[str, str]:
    """``(plan, why)`` for ``resume=auto`` in ``folder`` (its run record ``record``; ``own``: the
    names this process already made there, Hydra's ``.hydra/`` and log file, the lock):
    :data:`FRESH` nothing of a run is there; :data:`RESUME` this config's unfinished run made by
    this code; :data:`DONE` that run, finished; :data:`REPLACE` another run's files (another
    config, other code, or files without a record), which :func:`set_aside` moves away."""
    folder = Path(folder)
    left = others(folder, own)
    if record is None:
        return (
            (REPLACE, f"files without a run record ({', '.join(left[:3])})")
            if left
            else (FRESH, "")
        )
    if record.get("config_hash") != cfg_hash:
        return REPLACE, f"a run of another config (hash {record.get('config_hash')})"
    if record.get("code_hash") != code:
        return (
            REPLACE,
            f"a run of this config made by other code (pedpnp {record.get('code_hash')})",
        )
    if is_finished(folder, record):
        return DONE, "this config's finished run"
    return RESUME, "this config's unfinished run"


def set_aside(folder: str | os.PathLike[str], own: Collection[str] = ()) -> Path:
    """Move what ``folder`` holds, except ``own`` (see :func:`auto_plan`), into a new sibling
    ``<folder>.replaced-<time>`` and return it; the log files among ``own`` are copied there too
    (they hold the earlier run's lines). The run record goes last, so that a move cut short
    leaves a folder that is still another run's (the next ``resume=auto`` moves the rest). Nothing
    is deleted; Hydra has already replaced the earlier run's ``.hydra/`` (its resolved
    ``config.yaml`` is moved)."""
    import shutil

    folder = Path(folder)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    dest = folder.with_name(f"{folder.name}.replaced-{stamp}")
    n = 1
    while dest.exists():
        dest = folder.with_name(f"{folder.name}.replaced-{stamp}-{n}")
        n += 1
    dest.mkdir()
    own = {*own, RUN_LOCK}
    for path in sorted(folder.iterdir(), key=lambda p: (p.name == RUN_RECORD, p.name)):
        if path.name not in own:
            path.rename(dest / path.name)
        elif path.is_file() and path.suffix == ".log":
            shutil.copy2(path, dest / path.name)
    return dest


# --------------------------------------------------------------------------- the lock


class RunLockedError(RuntimeError):
    """Another live process holds the folder's :data:`RUN_LOCK`."""

    def __init__(self, folder: Path, pid: int | None, host: str | None) -> None:
        self.folder, self.pid, self.host = folder, pid, host
        where = "" if host in (None, socket.gethostname()) else f" on host {host}"
        hint = (
            f"if that process is gone, delete {folder / RUN_LOCK}"
            if where
            else "wait for it to end or stop it"
        )
        super().__init__(
            f"run folder {folder} is in use by PID {pid}{where} ({folder / RUN_LOCK}); "
            f"a second process would train into the same checkpoints and MLflow run; {hint}"
        )


def _start_time(pid: int) -> str | None:
    """The process's start time in clock ticks since boot (``/proc/<pid>/stat`` field 22), which
    tells a reused PID from the one that took the lock; ``None`` where there is no ``/proc``."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return stat.rsplit(")", 1)[-1].split()[19]


def _alive(info: dict[str, Any]) -> bool:
    """Whether the lock's owner still runs. A lock taken on another host cannot be checked and
    counts as live."""
    if info.get("host") not in (None, socket.gethostname()):
        return True
    pid = int(info["pid"])
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process: alive
        pass
    started = info.get("start")
    return started is None or _start_time(pid) in (None, started)


class RunLock:
    """``<folder>/pedpnp_run.lock``: created with ``O_CREAT | O_EXCL`` holding the owner's PID,
    host and process start time; removed by :meth:`release`. A lock whose process is gone (a
    SIGKILL) is taken over with a warning; a live one raises :class:`RunLockedError`. Take-overs
    are serialised by an ``flock`` on the folder, so two processes never both take one."""

    def __init__(self, folder: str | os.PathLike[str]) -> None:
        self.folder = Path(folder)
        self.path = self.folder / RUN_LOCK
        self.held = False

    def _owner(self) -> dict[str, Any]:
        return {"pid": os.getpid(), "host": socket.gethostname(), "start": _start_time(os.getpid())}

    def _create(self) -> bool:
        try:
            fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            return False
        with os.fdopen(fd, "w") as fh:
            fh.write(json.dumps(self._owner()) + "\n")
        self.held = True
        return True

    def read(self) -> dict[str, Any] | None:
        """The lock's owner (``{"pid", "host", "start"}``), ``{}`` when unreadable, ``None`` when
        there is no lock."""
        try:
            text = self.path.read_text()
        except FileNotFoundError:
            return None
        try:
            info = json.loads(text)
            int(info["pid"])
        except (ValueError, KeyError, TypeError):
            return {}
        return info

    def acquire(self) -> RunLock:
        self.folder.mkdir(parents=True, exist_ok=True)
        for _ in range(5):
            if self._create():
                return self
            with _folder_flock(self.folder):
                info = self.read()
                for _ in range(10):  # being written by the process that just created it
                    if info != {}:
                        break
                    time.sleep(0.1)
                    info = self.read()
                if info is None:  # released meanwhile
                    continue
                if info and info["pid"] != os.getpid() and _alive(info):
                    raise RunLockedError(self.folder, int(info["pid"]), info.get("host"))
                if info.get("pid") != os.getpid():
                    log.warning(
                        "taking over the stale lock %s of PID %s (that process is gone: killed?)",
                        self.path,
                        info.get("pid", "?"),
                    )
                self.path.unlink(missing_ok=True)
                if self._create():
                    return self
        info = self.read() or {}
        raise RunLockedError(self.folder, info.get("pid"), info.get("host"))

    def release(self) -> None:
        """Remove the lock if this process holds it."""
        if self.held and (self.read() or {}).get("pid") == os.getpid():
            self.path.unlink(missing_ok=True)
        self.held = False

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()


@contextlib.contextmanager
def _folder_flock(folder: Path) -> Iterator[None]:
    """An exclusive ``flock`` on the folder itself (nothing where ``fcntl`` is missing)."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        yield
        return
    fd = os.open(folder, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)
