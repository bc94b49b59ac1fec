"""The run folder's record, lock and lookup (``pedpnp.runs.resume``), in-process: a run that never
reached MLflow is resumable from its folder, a live second process is kept out of a folder, a
dead one's lock is taken over, a finished run is recognised."""

from __future__ import annotations

import json
import logging
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import mlflow
import pytest

from pedpnp.runs.resume import (
    CONFIG_HASH_TAG,
    DONE,
    FINISHED,
    FRESH,
    OUT_DIR_TAG,
    REPLACE,
    RESUME,
    RUN_LOCK,
    RUN_RECORD,
    ResumeError,
    RunLock,
    RunLockedError,
    _start_time,
    auto_plan,
    code_hash,
    find_resume,
    is_finished,
    read_record,
    set_aside,
    update_record,
    write_record,
)


@pytest.fixture
def down(tmp_path: Path) -> str:
    """An MLflow store that cannot be opened: its folder is a file."""
    (tmp_path / "not-a-folder").write_text("")
    return f"sqlite:///{tmp_path}/not-a-folder/mlflow.db"


def _record(folder: Path, cfg_hash: str, run_id: str | None = None, **more) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    write_record(folder, {"config_hash": cfg_hash, "run_id": run_id, **more})
    return folder


# --------------------------------------------------------------------------- lookup


def test_a_run_without_an_mlflow_run_id_is_resumed_from_its_folder(tmp_path: Path, down) -> None:
    """The review's m04: the record of a run that started while MLflow was down says
    ``run_id: null``; that used to be "does not record this config" (exit 2)."""
    out = _record(tmp_path / "run", "h-offline", None, status="running")
    assert find_resume("h-offline", out, down, "pedpnp") == (None, out)
    assert find_resume("h-offline", out, f"sqlite:///{tmp_path}/mlflow.db", "pedpnp") == (None, out)
    with pytest.raises(ResumeError, match="cannot search MLflow"):
        find_resume("h-other", out, down, "pedpnp")


def test_a_new_output_folder_finds_the_newest_sibling_run_of_its_config(
    tmp_path: Path, down: str
) -> None:
    """``outputs/<time>/``: ``resume=true`` without a fixed folder finds an offline-started run
    beside the new folder, also while MLflow is unreachable; the newest of the config wins."""
    outputs = tmp_path / "outputs"
    _record(outputs / "t1", "h-sib", None, started=100.0)
    _record(outputs / "t2", "h-sib", "r2", started=200.0)
    _record(outputs / "t3", "h-else", None, started=300.0)
    new = outputs / "t4"
    new.mkdir()
    assert find_resume("h-sib", new, down, "pedpnp") == ("r2", outputs / "t2")
    assert find_resume("h-else", new, down, "pedpnp") == (None, outputs / "t3")
    with pytest.raises(ResumeError, match="no run of this config"):
        find_resume("h-none", new, f"sqlite:///{tmp_path}/mlflow.db", "pedpnp")


def test_mlflow_and_sibling_folders_the_newer_run_wins(tmp_path: Path) -> None:
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    client = mlflow.MlflowClient(tracking_uri=uri)
    exp = client.create_experiment("pedpnp", artifact_location=str(tmp_path / "art"))
    tags = {CONFIG_HASH_TAG: "h-both", OUT_DIR_TAG: str(tmp_path / "outputs" / "online")}
    run = client.create_run(exp, tags=tags)
    started = run.info.start_time / 1000
    outputs = tmp_path / "outputs"
    _record(outputs / "older", "h-both", None, started=started - 60)
    new = outputs / "new"
    new.mkdir()
    assert find_resume("h-both", new, uri, "pedpnp") == (run.info.run_id, outputs / "online")
    _record(outputs / "newer", "h-both", None, started=started + 60)
    assert find_resume("h-both", new, uri, "pedpnp") == (None, outputs / "newer")


# --------------------------------------------------------------------------- record


def test_update_record_keeps_the_other_fields_and_needs_a_record(tmp_path: Path) -> None:
    _record(tmp_path, "h", None, checkpoint="c.ckpt")
    update_record(tmp_path, run_id="r9")
    info = read_record(tmp_path)
    assert info["run_id"] == "r9" and info["checkpoint"] == "c.ckpt" and "updated" in info
    assert update_record(tmp_path / "none", run_id="x") is None
    assert not (tmp_path / "none").exists()
    (tmp_path / RUN_RECORD).write_text('{"config_hash": "h", "ru')  # torn: treated as none
    assert read_record(tmp_path) is None


def test_is_finished_needs_the_outputs_and_a_finished_status(tmp_path: Path) -> None:
    out = tmp_path / "run"
    (out / "checkpoints").mkdir(parents=True)
    record = {"config_hash": "h", "status": FINISHED}
    assert not is_finished(out, record)  # no model.ckpt / metrics.json yet
    (out / "model.ckpt").write_bytes(b"x")
    assert not is_finished(out, record)
    (out / "metrics.json").write_text("{}")
    assert is_finished(out, record)
    assert not is_finished(out, {**record, "status": "running"})  # a rerun in the folder
    assert not is_finished(out, None)
    # a record written before records had a status: metrics.json newer than last.ckpt
    last = out / "checkpoints" / "last.ckpt"
    last.write_bytes(b"x")
    os.utime(last, (time.time() - 100, time.time() - 100))
    assert is_finished(out, {"config_hash": "h"})
    os.utime(last, (time.time() + 100, time.time() + 100))
    assert not is_finished(out, {"config_hash": "h"})


def test_a_test_false_run_is_finished_without_metrics_json(tmp_path: Path) -> None:
    out = tmp_path / "run"
    out.mkdir()
    record = {"config_hash": "h", "status": FINISHED, "tested": False}
    assert not is_finished(out, record)  # no model.ckpt yet
    (out / "model.ckpt").write_bytes(b"x")
    assert is_finished(out, record)
    assert not is_finished(out, {**record, "status": "running"})
    assert not is_finished(out, {**record, "tested": True})  # a tested run needs its metrics


# --------------------------------------------------------------------------- lock


@pytest.fixture
def live_pid():
    proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    yield proc.pid
    proc.kill()
    proc.wait()


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def _write_lock(folder: Path, pid: int, **more) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / RUN_LOCK
    path.write_text(json.dumps({"pid": pid, "host": socket.gethostname(), **more}) + "\n")
    return path


def test_lock_is_exclusive_holds_the_pid_and_is_released(tmp_path: Path) -> None:
    lock = RunLock(tmp_path / "run").acquire()
    path = tmp_path / "run" / RUN_LOCK
    assert json.loads(path.read_text())["pid"] == os.getpid()
    lock.release()
    assert not path.exists()
    other = _write_lock(tmp_path / "x", 1234567)  # someone else's lock: release leaves it
    RunLock(tmp_path / "x").release()
    assert other.exists()


def test_a_live_lock_refuses_naming_folder_and_pid(tmp_path: Path, live_pid: int) -> None:
    path = _write_lock(tmp_path / "run", live_pid, start=_start_time(live_pid))
    with pytest.raises(RunLockedError) as err:
        RunLock(tmp_path / "run").acquire()
    assert err.value.pid == live_pid
    message = str(err.value)
    assert f"PID {live_pid}" in message and str(tmp_path / "run") in message
    assert "\n" not in message
    assert json.loads(path.read_text())["pid"] == live_pid  # left alone


def test_a_dead_owners_lock_is_taken_over_with_a_warning(tmp_path: Path, caplog) -> None:
    dead = _dead_pid()
    _write_lock(tmp_path / "run", dead)
    with caplog.at_level(logging.WARNING, logger="pedpnp.runs.resume"):
        lock = RunLock(tmp_path / "run").acquire()
    assert json.loads(lock.path.read_text())["pid"] == os.getpid()
    warned = [r.getMessage() for r in caplog.records if "stale lock" in r.getMessage()]
    assert len(warned) == 1 and f"PID {dead}" in warned[0]
    lock.release()


def test_a_reused_pid_or_a_garbled_lock_is_stale(tmp_path: Path, live_pid: int) -> None:
    """A live PID with another start time is a new process that got the dead owner's PID; a lock
    holding no PID (its writer was killed between creating and writing it) is stale too."""
    _write_lock(tmp_path / "a", live_pid, start="1")
    RunLock(tmp_path / "a").acquire().release()
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / RUN_LOCK).write_text("")
    RunLock(tmp_path / "b").acquire().release()


def test_a_lock_on_another_host_counts_as_live(tmp_path: Path) -> None:
    path = _write_lock(tmp_path / "run", _dead_pid())
    info = json.loads(path.read_text())
    path.write_text(json.dumps({**info, "host": "elsewhere"}))
    with pytest.raises(RunLockedError, match=r"on host elsewhere.*delete"):
        RunLock(tmp_path / "run").acquire()


TAKE = """
import sys, time
from pathlib import Path
from pedpnp.runs.resume import RunLock, RunLockedError
folder, go, release = (Path(a) for a in sys.argv[1:])
print("ready", flush=True)
while not go.exists():
    time.sleep(0.01)
try:
    lock = RunLock(folder).acquire()
except RunLockedError:
    print("refused", flush=True)
else:
    print("acquired", flush=True)
    while not release.exists():
        time.sleep(0.01)
    lock.release()
"""


def test_processes_racing_for_a_stale_lock_let_exactly_one_in(tmp_path: Path) -> None:
    _write_lock(tmp_path / "run", _dead_pid())
    go, release = tmp_path / "go", tmp_path / "release"
    args = [sys.executable, "-c", TAKE, str(tmp_path / "run"), str(go), str(release)]
    procs = [subprocess.Popen(args, stdout=subprocess.PIPE, text=True) for _ in range(4)]
    try:
        assert [p.stdout.readline().strip() for p in procs] == ["ready"] * 4
        go.touch()  # all four try at once
        results = sorted(p.stdout.readline().strip() for p in procs)
        release.touch()
        assert results == ["acquired", "refused", "refused", "refused"]
        for p in procs:
            assert p.wait(timeout=30) == 0
    finally:
        release.touch()
        for p in procs:
            p.kill()
    assert not (tmp_path / "run" / RUN_LOCK).exists()


# ------------------------------------------------------------------ resume=auto (DVC's train stage)


def _folder(tmp_path: Path, status: str = "running", cfg: str = "c1", code: str = "k1") -> Path:
    out = tmp_path / "seed0"
    (out / "checkpoints").mkdir(parents=True)
    (out / "checkpoints" / "last.ckpt").write_bytes(b"ckpt")
    (out / ".hydra").mkdir()
    (out / "train.log").write_text("the earlier run's lines\n")
    record = {"config_hash": cfg, "code_hash": code, "status": status, "run_id": "r1"}
    if status == FINISHED:
        (out / "model.ckpt").write_bytes(b"m")
        (out / "metrics.json").write_text("{}")
    write_record(out, record)
    return out


OWN = {".hydra", "train.log"}


def test_auto_plan_in_an_empty_or_hydra_only_folder_is_a_fresh_run(tmp_path: Path) -> None:
    assert auto_plan(tmp_path / "missing", None, "c1", "k1", OWN) == (FRESH, "")
    out = tmp_path / "run"
    (out / ".hydra").mkdir(parents=True)
    (out / "train.log").write_text("")
    (out / RUN_LOCK).write_text("{}")
    assert auto_plan(out, None, "c1", "k1", OWN) == (FRESH, "")
    (out / "stray.txt").write_text("x")
    plan, why = auto_plan(out, None, "c1", "k1", OWN)
    assert plan == REPLACE and "stray.txt" in why


@pytest.mark.parametrize(
    ("status", "cfg", "code", "plan", "fragment"),
    [
        ("running", "c1", "k1", RESUME, "unfinished"),
        ("failed", "c1", "k1", RESUME, "unfinished"),
        (FINISHED, "c1", "k1", DONE, "finished"),
        ("running", "c2", "k1", REPLACE, "another config (hash c2)"),
        (FINISHED, "c1", "k0", REPLACE, "other code (pedpnp k0)"),
        ("running", "c1", None, REPLACE, "other code"),  # a record from before code hashes
    ],
)
def test_auto_plan_resumes_only_this_config_and_code(tmp_path, status, cfg, code, plan, fragment):
    out = _folder(tmp_path, status, cfg, code)
    got, why = auto_plan(out, read_record(out), "c1", "k1", OWN)
    assert got == plan and fragment in why


def test_set_aside_moves_the_earlier_run_and_keeps_this_processs_files(tmp_path: Path) -> None:
    out = _folder(tmp_path)
    (out / RUN_LOCK).write_text("{}")
    before = {p.relative_to(out) for p in out.rglob("*")}
    dest = set_aside(out, OWN)
    assert dest.parent == out.parent and dest.name.startswith("seed0.replaced-")
    assert sorted(p.name for p in out.iterdir()) == sorted([".hydra", "train.log", RUN_LOCK])
    moved = {p.relative_to(dest) for p in dest.rglob("*")}
    assert moved == before - {Path(".hydra"), Path(RUN_LOCK)}  # the log copied, not moved
    assert (dest / "checkpoints" / "last.ckpt").read_bytes() == b"ckpt"
    assert (dest / "train.log").read_text() == (out / "train.log").read_text()
    again = set_aside(out, OWN)  # a second replacement in the same second gets its own folder
    assert again != dest and again.is_dir() and dest.is_dir()


def test_set_aside_moves_the_record_last(tmp_path: Path, monkeypatch) -> None:
    """A move cut short (a kill) leaves the record in place: the folder is still another run's."""
    out = _folder(tmp_path)
    moved: list[str] = []
    real = Path.rename

    def rename(self: Path, target):
        moved.append(self.name)
        if len(moved) == 2:
            raise KeyboardInterrupt  # killed after the first entry
        return real(self, target)

    monkeypatch.setattr(Path, "rename", rename)
    with pytest.raises(KeyboardInterrupt):
        set_aside(out, OWN)
    assert (out / RUN_RECORD).is_file() and read_record(out)["config_hash"] == "c1"
    monkeypatch.undo()
    assert set_aside(out, OWN).joinpath(RUN_RECORD).is_file()
    assert not (out / RUN_RECORD).exists()


def test_code_hash_follows_the_package_files(tmp_path: Path, monkeypatch) -> None:
    import pedpnp

    fake = tmp_path / "pedpnp"
    (fake / "__pycache__").mkdir(parents=True)
    (fake / "__init__.py").write_text("x = 1\n")
    monkeypatch.setattr(pedpnp, "__file__", str(fake / "__init__.py"))
    code_hash.cache_clear()
    try:
        first = code_hash()
        (fake / "__pycache__" / "__init__.cpython.pyc").write_bytes(b"bytecode")
        code_hash.cache_clear()
        assert code_hash() == first  # bytecode does not count
        (fake / "__init__.py").write_text("x = 2\n")
        code_hash.cache_clear()
        assert code_hash() != first
    finally:
        code_hash.cache_clear()
