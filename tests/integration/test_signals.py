"""SIGTERM outside ``fit``: ``simulate`` and ``evaluate`` end with one line and exit status 143,
and leave only complete outputs (every scene file loads; no ``metrics.json`` of a half-done
evaluation)."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from tests.helpers.runs import run_env

from pedpnp.data.cache import load_scene

SMOKE = ["scale=smoke", "trainer.enable_progress_bar=false"]


def _wait_for(pred, proc: subprocess.Popen, timeout: float = 120.0) -> None:
    end = time.monotonic() + timeout
    while not pred():
        assert proc.poll() is None, proc.communicate()[1][-3000:]
        assert time.monotonic() < end, "timed out"
        time.sleep(0.05)


def _sigterm_mid_generation(module: str, tmp_path: Path, run_dir: Path) -> tuple[list[str], str]:
    """``python -m <module>`` at smoke scale generating 40 training scenes on one worker,
    SIGTERM once two are written; returns ``(argv, stderr)`` after checking exit 143, no
    traceback and that every scene file written loads."""
    env = run_env(tmp_path)
    args = [sys.executable, "-m", module, *SMOKE, "data.generate_workers=1"]
    args += ["data.splits.train=[0,40]", f"hydra.run.dir={run_dir}"]
    proc = subprocess.Popen(args, cwd=tmp_path, env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)  # fmt: skip
    _wait_for(lambda: len(list((tmp_path / "cache").rglob("train/scene_*.npz"))) >= 2, proc)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143, err[-3000:]
    assert "Traceback" not in err
    for path in (tmp_path / "cache").rglob("train/scene_*.npz"):
        assert load_scene(path)  # complete files only
    return args, err


def test_sigterm_in_simulate_leaves_complete_scenes_and_one_line(tmp_path: Path) -> None:
    env = run_env(tmp_path)
    args, err = _sigterm_mid_generation("pedpnp.simulate", tmp_path, tmp_path / "sim")
    lines = [x for x in err.splitlines() if "SIGTERM" in x]
    assert lines == [
        "SIGTERM: stopped simulate; the scene files written are complete; rerun the same "
        "command to generate the rest"
    ]
    written = sorted((tmp_path / "cache").rglob("train/scene_*.npz"))
    assert 2 <= len(written) < 40
    done = subprocess.run(args, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    assert len(list((tmp_path / "cache").rglob("train/scene_*.npz"))) == 40


@pytest.mark.slow
def test_sigterm_in_evaluate_publishes_nothing(tmp_path: Path) -> None:
    env = run_env(tmp_path)
    train = subprocess.run(
        [sys.executable, "-m", "pedpnp.train", *SMOKE, f"hydra.run.dir={tmp_path}/train"],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert train.returncode == 0, train.stderr[-3000:]
    out = tmp_path / "eval"
    args = [sys.executable, "-m", "pedpnp.evaluate", f"ckpt={tmp_path}/train/model.ckpt", *SMOKE]
    args += [f"out_dir={out}", f"hydra.run.dir={out}", "log_mlflow=false"]
    args += ["bootstrap.replicates=100000"]  # a long bootstrap: the signal lands in it
    proc = subprocess.Popen(args, cwd=tmp_path, env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)  # fmt: skip
    _wait_for(lambda: (out / ".partial" / "metrics.json").is_file(), proc, timeout=240)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143, err[-3000:]
    assert f"SIGTERM: stopped evaluate; nothing new was published into {out}" in err
    assert "Traceback" not in err
    assert not (out / "metrics.json").exists() and not (out / "bootstrap.npz").exists()


def test_sigterm_while_train_builds_its_cache_is_one_line_and_frees_the_folder(
    tmp_path: Path,
) -> None:
    run = tmp_path / "run"
    _, err = _sigterm_mid_generation("pedpnp.train", tmp_path, run)
    lines = [x for x in err.splitlines() if "SIGTERM" in x]
    assert lines == [
        "SIGTERM: stopped train while it built the data and the network; nothing was trained "
        "and the scene files written are complete; rerun the same command"
    ]
    assert not (run / "pedpnp_run.lock").exists()  # the folder is free for the rerun
    if (tmp_path / "mlflow.db").exists():  # the cache is built before any MLflow run exists
        import mlflow

        client = mlflow.MlflowClient(tracking_uri=f"sqlite:///{tmp_path}/mlflow.db")
        exps = [e.experiment_id for e in client.search_experiments()]
        assert not [r for r in client.search_runs(exps) if r.info.status == "RUNNING"]
