"""Search and scale-out (the ``sweep`` extra): the Optuna search sweep, the joblib launcher with
parallel jobs under one MLflow parent, and the SLURM DDP launcher config.

The plugins are required, not optional, here: a missing one fails with the install command.
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys
import time
from pathlib import Path

import mlflow
import pytest
import yaml
from hydra import compose, initialize_config_dir
from tests.helpers.paths import CONF
from tests.helpers.runs import run_env

PLUGINS = ("hydra_plugins.hydra_optuna_sweeper", "hydra_plugins.hydra_joblib_launcher")
SMOKE = ["scale=smoke", "trainer.max_epochs=1", "trainer.enable_progress_bar=false"]


def test_sweep_extra_is_installed():
    missing = [m for m in (*PLUGINS, "hydra_plugins.hydra_submitit_launcher") if not _has(m)]
    assert not missing, f"{missing}: pip install -e '.[sweep]'"


def _has(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except ModuleNotFoundError:
        return False


def _hydra_cfg(*overrides: str):
    with initialize_config_dir(version_base="1.3", config_dir=str(CONF)):
        return compose("config", overrides=list(overrides), return_hydra_config=True)


def test_search_sweep_composes_with_direction_from_optimized_mode():
    cfg = _hydra_cfg("+sweep=search")
    sweeper = cfg.hydra.sweeper
    assert sweeper._target_.endswith("OptunaSweeper")
    assert sweeper.direction == "maximize" and sweeper.storage is None
    assert sweeper.sampler._target_.endswith("TPESampler") and sweeper.sampler.seed == 0
    assert set(sweeper.params) == {
        "optim.lr",
        "loss.weights.reg",
        "loss.weights.pred",
        "loss.weights.scene",
    }
    cfg = _hydra_cfg("+sweep=search", "optimized_mode=min", "optimized_metric=val/motion_nll")
    assert cfg.hydra.sweeper.direction == "minimize"


def test_slurm_ddp_launcher_runs_one_task_per_device():
    cfg = _hydra_cfg("hydra/launcher=slurm_ddp", "trainer=ddp", "trainer.devices=4")
    launcher = cfg.hydra.launcher
    assert launcher._target_.endswith("SlurmLauncher")
    assert (launcher.tasks_per_node, launcher.gpus_per_node, launcher.nodes) == (4, 4, 1)
    cfg = _hydra_cfg("hydra/launcher=slurm_ddp", "trainer=ddp", "trainer.num_nodes=2")
    assert (cfg.hydra.launcher.tasks_per_node, cfg.hydra.launcher.nodes) == (2, 2)
    local = _hydra_cfg("hydra/launcher=local").hydra.launcher
    assert local._target_.endswith("JoblibLauncher") and local.n_jobs == 2


def _multirun(root: Path, *args: str) -> float:
    env = run_env(root)
    t0 = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-m", "pedpnp.train", "-m", *args, f"hydra.sweep.dir={root}/multirun"],
        cwd=root,
        env=env,
        capture_output=True,
        text=True,
        timeout=500,
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    return time.perf_counter() - t0


def _parent_and_children(root: Path) -> tuple[mlflow.entities.Run, list[mlflow.entities.Run]]:
    client = mlflow.MlflowClient(tracking_uri=f"sqlite:///{root}/mlflow.db")
    runs = client.search_runs([client.get_experiment_by_name("pedpnp").experiment_id])
    (parent,) = [r for r in runs if r.data.tags.get("kind") == "sweep-parent"]
    children = [r for r in runs if r.data.tags.get("mlflow.parentRunId") == parent.info.run_id]
    assert len(runs) == 1 + len(children)  # no orphan runs
    assert parent.info.status == "FINISHED"
    assert all(c.info.status == "FINISHED" for c in children)
    return parent, children


@pytest.mark.slow
def test_optuna_search_two_trials(tmp_path):
    elapsed = _multirun(tmp_path, "+sweep=search", "hydra.sweeper.n_trials=2", *SMOKE)
    print(f"optuna, 2 trials at scale=smoke: {elapsed:.1f} s")
    parent, children = _parent_and_children(tmp_path)
    assert parent.info.run_name == "sweep:search" and len(children) == 2
    lrs = {c.data.params["optim.lr"] for c in children}
    assert len(lrs) == 2  # the sampler drew two points
    for c in children:
        assert 1e-4 <= float(c.data.params["optim.lr"]) <= 3e-3
        assert 0.25 <= float(c.data.params["loss.weights.scene"]) <= 2.0
    result = yaml.safe_load((tmp_path / "multirun" / "optimization_results.yaml").read_text())
    assert result["name"] == "optuna"
    assert set(result["best_params"]) == {
        "optim.lr",
        "loss.weights.reg",
        "loss.weights.pred",
        "loss.weights.scene",
    }
    # the best value is the larger of the trials' returned (best validation) metric
    best = max(c.data.metrics["val/scene_avg_map"] for c in children)
    assert result["best_value"] == pytest.approx(best, rel=1e-5)


@pytest.mark.slow
def test_joblib_runs_two_jobs_in_parallel_under_one_parent(tmp_path):
    elapsed = _multirun(tmp_path, "hydra/launcher=local", "seed=0,1", *SMOKE)
    print(f"joblib, 2 parallel jobs at scale=smoke: {elapsed:.1f} s")
    parent, children = _parent_and_children(tmp_path)
    assert parent.info.run_name == "sweep:multirun"
    assert sorted(c.data.tags["seed"] for c in children) == ["0", "1"]
    assert all("val/scene_avg_map" in c.data.metrics for c in children)
    a, b = (c.info for c in children)
    assert a.start_time < b.end_time and b.start_time < a.end_time  # they overlapped
