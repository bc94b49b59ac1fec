"""End to end: how `python -m pedpnp.train` fails (docs/reliability.md, exit codes): a diverging
learning rate exits 3 with a checkpoint, an unexpected error exits 1 with one paragraph, and
neither leaves its MLflow run RUNNING."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import mlflow
import pytest
from tests.helpers.runs import run_env


def _env(root: Path) -> dict[str, str]:
    return run_env(root, OMP_NUM_THREADS="1")


def _statuses(root: Path) -> list[str]:
    client = mlflow.MlflowClient(tracking_uri=f"sqlite:///{root}/mlflow.db")
    exp = client.get_experiment_by_name("pedpnp")
    assert exp is not None
    return [r.info.status for r in client.search_runs([exp.experiment_id])]


@pytest.mark.parametrize("policy", ["stop", "skip"])
def test_diverging_lr_exits_3_with_a_checkpoint_and_a_failed_run(tmp_path: Path, policy: str):
    """``optim.lr=1e30``: the first update gives NaN/Inf outputs, which are caught before the
    losses (some refuse them), under either nan policy."""
    args = ["scale=smoke", "optim.lr=1e30", "trainer.max_epochs=1", f"nan_policy={policy}"]
    args.append(f"hydra.run.dir={tmp_path}/run")
    proc = subprocess.run(
        [sys.executable, "-m", "pedpnp.train", *args],
        cwd=tmp_path,
        env=_env(tmp_path),
        capture_output=True,
        text=True,
        timeout=300,
    )
    out = proc.stdout + proc.stderr
    assert proc.returncode == 3, out[-4000:]
    assert "non-finite output" in out and "Traceback" not in out
    assert list((tmp_path / "run" / "checkpoints").glob("nonfinite-step*.ckpt")), out[-4000:]
    assert _statuses(tmp_path) == ["FAILED"]


def test_unexpected_error_exits_1_with_one_paragraph_and_a_failed_run(tmp_path: Path):
    """An error no exit status is mapped to, after the MLflow run was opened: status 1, one
    paragraph naming the error and the log file (the traceback is in that file), run FAILED."""
    code = (
        "import sys\n"
        "import pedpnp.cli.train as t\n"
        "def boom(cfg):\n"
        "    raise KeyError('injected\\nsecond line')\n"
        "t.make_callbacks = boom\n"
        "sys.argv = ['train', *sys.argv[1:]]\n"
        "t.cli()\n"
    )
    args = ["scale=smoke", "trainer.max_epochs=1", f"hydra.run.dir={tmp_path}/run"]
    proc = subprocess.run(
        [sys.executable, "-c", code, *args],
        cwd=tmp_path,
        env=_env(tmp_path),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 1, proc.stderr[-4000:]
    log = tmp_path / "run" / "train.log"
    expected = f"run failed: KeyError: 'injected\\nsecond line' (log: {log})"
    lines = [x for x in proc.stderr.splitlines() if x.startswith("run failed:")]
    assert lines == [expected], proc.stderr[-4000:]
    assert "Traceback" not in proc.stdout + proc.stderr
    assert "Traceback" in log.read_text() and "boom" in log.read_text()
    assert _statuses(tmp_path) == ["FAILED"]


def test_a_non_store_error_is_raised_not_reported_as_mlflow_unreachable(tmp_path: Path, caplog):
    """Only store errors (MLflow, SQLite, SQLAlchemy, OS/connection) switch the logger offline;
    a bad argument (here: a figure MLflow cannot draw) propagates and the logger stays online."""
    from pedpnp.runs.logger import ResilientMLFlowLogger

    logger = ResilientMLFlowLogger(
        experiment_name="pedpnp",
        tracking_uri=f"sqlite:///{tmp_path}/mlflow.db",
        fallback_dir=str(tmp_path / "out"),
    )
    with caplog.at_level("WARNING", logger="pedpnp.runs.logger"), pytest.raises(TypeError):
        logger.experiment.log_figure(logger.run_id, object(), "figures/x.png")
    assert not logger.offline
    assert not [r for r in caplog.records if "MLflow unreachable" in r.message]
    logger.log_metrics({"m": 1.0}, step=0)  # still logging to the store
    logger.finalize("success")
    assert _statuses(tmp_path) == ["FINISHED"]


@pytest.fixture
def tiny_disk(tmp_path: Path):
    """A 700 kB tmpfs (a disk that fills during the first checkpoints of a smoke run); skipped
    where this process may not mount one (not root, no tmpfs)."""
    import os

    disk = tmp_path / "tiny"
    disk.mkdir()
    if os.geteuid() != 0:
        pytest.skip("needs root to mount a 700 kB tmpfs (a full disk)")
    mounted = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=700k", "tmpfs", str(disk)],
        capture_output=True,
        text=True,
    )
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {mounted.stderr.strip()}")
    yield disk
    subprocess.run(["umount", "-l", str(disk)], check=True)


@pytest.mark.slow  # two smoke runs: about 30 s
def test_a_full_disk_stops_with_one_line_and_resumes_once_there_is_space(tmp_path, tiny_disk):
    """x01: the run folder on a disk that fills while ``last.ckpt`` is written. Status 1 and one
    line saying the disk is full, naming the file and ``resume=true`` (torch's own message is
    ``unexpected pos``); no partial file left; the MLflow run FAILED. With space again,
    ``resume=true`` continues from the epoch checkpoint written before (``last.ckpt`` is
    missing) and the same MLflow run ends FINISHED."""
    out = tiny_disk / "run"
    args = ["scale=smoke", "model=fcn", "trainer.enable_progress_bar=false", f"hydra.run.dir={out}"]
    first = subprocess.run(
        [sys.executable, "-m", "pedpnp.train", *args], cwd=tmp_path, env=_env(tmp_path),
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    said = first.stdout + first.stderr
    assert first.returncode == 1, said[-4000:]
    assert "Traceback" not in said
    lines = [x for x in first.stderr.splitlines() if x.startswith("run failed")]
    assert len(lines) == 1 and lines[0].startswith("run failed: disk full: [Errno 28]"), said[
        -3000:
    ]
    assert str(out / "checkpoints" / "last.ckpt") in lines[0] and "resume=true" in lines[0]
    assert not list(out.rglob("*.tmp*"))  # the partial write was removed
    assert _statuses(tmp_path) == ["FAILED"]

    subprocess.run(["mount", "-o", "remount,size=64m", str(tiny_disk)], check=True)
    second = subprocess.run(
        [sys.executable, "-m", "pedpnp.train", *args, "resume=true"], cwd=tmp_path,
        env=_env(tmp_path), capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    said = second.stdout + second.stderr
    assert second.returncode == 0, said[-4000:]
    assert "last.ckpt does not exist (its write failed?); resuming from epoch=" in said
    assert (out / "metrics.json").is_file() and _statuses(tmp_path) == ["FINISHED"]


def test_a_log_file_that_cannot_be_written_is_reported_once(tmp_path, capsys):
    """A full disk makes every write to ``train.log`` fail; logging's default would print a
    traceback per record. Now one stderr line names the file, and logging goes on."""
    import logging

    from pedpnp.cli._errors import report_log_errors_once

    root = logging.getLogger()
    handler = logging.FileHandler(tmp_path / "train.log")
    root.addHandler(handler)
    try:
        report_log_errors_once()
        report_log_errors_once()  # idempotent
        handler.stream.close()  # every write now fails, as on a full disk
        for i in range(3):
            logging.getLogger("pedpnp.test").warning("line %d", i)
    finally:
        root.removeHandler(handler)
    err = capsys.readouterr().err
    assert "Traceback" not in err and "--- Logging error ---" not in err
    lines = [x for x in err.splitlines() if "logging to" in x]
    assert len(lines) == 1 and str(tmp_path / "train.log") in lines[0]
    assert "ValueError: I/O operation on closed file" in lines[0]


def test_ctrl_c_before_training_exits_130_with_one_line(tmp_path: Path):
    """Ctrl-C outside ``fit`` and ``test`` (here while the data and model are built): exit 130 and
    one warning, no traceback."""
    code = (
        "import sys\n"
        "import pedpnp.cli.train as t\n"
        "def interrupted(cfg):\n"
        "    raise KeyboardInterrupt\n"
        "t._build = interrupted\n"
        "sys.argv = ['train', *sys.argv[1:]]\n"
        "t.cli()\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code, "scale=smoke", f"hydra.run.dir={tmp_path}/run"],
        cwd=tmp_path, env=_env(tmp_path), capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    said = proc.stdout + proc.stderr
    assert proc.returncode == 130, said[-3000:]
    assert "Traceback" not in said
    assert (
        "Ctrl-C: stopped train while it built the data and the network; nothing was trained" in said
    )


def test_a_constructor_config_error_removes_only_a_folder_made_for_it(tmp_path: Path):
    """``model.rounds=-1`` is refused by a constructor, after Hydra made the run folder: a new
    folder is removed again (a bad config writes nothing), an existing one is left as it was."""
    args = [sys.executable, "-m", "pedpnp.train", "scale=smoke", "model.rounds=-1"]
    new = subprocess.run(
        [*args, f"hydra.run.dir={tmp_path}/new"], cwd=tmp_path, env=_env(tmp_path),
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert new.returncode == 2 and "config error: model.rounds = -1" in new.stderr
    assert not (tmp_path / "new").exists()
    old = tmp_path / "old"
    (old / ".hydra").mkdir(parents=True)
    (old / "train.log").write_text("an earlier attempt's lines\n")
    again = subprocess.run(
        [*args, f"hydra.run.dir={old}"], cwd=tmp_path, env=_env(tmp_path),
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert again.returncode == 2
    assert (old / "train.log").read_text().startswith("an earlier attempt's lines\n")
