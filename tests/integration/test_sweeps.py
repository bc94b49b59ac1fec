"""Hydra multirun: one MLflow parent run per sweep with a nested child run per job."""

import subprocess
import sys
from pathlib import Path

import mlflow
import pytest
from hydra import compose, initialize_config_dir
from tests.helpers.paths import CONF
from tests.helpers.runs import run_env


def test_sweep_configs_compose():
    expected = {
        "ablation": ("+experiment", 5),
        "baselines": ("+experiment", 6),
        "lambdas": ("+experiment", 5),
        "scheduled_sampling": ("+experiment", 2),
        "seeds": ("seed", 3),
    }
    for name, (key, count) in expected.items():
        with initialize_config_dir(version_base="1.3", config_dir=str(CONF)):
            cfg = compose("config", overrides=[f"+sweep={name}"], return_hydra_config=True)
        values = str(cfg.hydra.sweeper.params[key]).split(",")
        assert len(values) == count, name
        for value in values:  # every option the sweep names exists
            with initialize_config_dir(version_base="1.3", config_dir=str(CONF)):
                compose("config", overrides=[f"{key}={value}"])


def _multirun(tmp_path: Path, *overrides: str, timeout: float = 400) -> list:
    """``python -m pedpnp.train -m <overrides> scale=smoke``; returns the experiment's runs."""
    env = run_env(tmp_path)
    proc = subprocess.run(
        [sys.executable, "-m", "pedpnp.train", "-m", *overrides, "scale=smoke"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    client = mlflow.MlflowClient(tracking_uri=f"sqlite:///{tmp_path}/mlflow.db")
    return client.search_runs([client.get_experiment_by_name("pedpnp").experiment_id])


def _parent_and_children(runs: list, sweep: str) -> tuple:
    parents = [r for r in runs if r.data.tags.get("kind") == "sweep-parent"]
    assert len(parents) == 1
    parent = parents[0]
    assert parent.info.status == "FINISHED" and parent.data.tags["sweep"] == sweep
    children = [r for r in runs if r.data.tags.get("mlflow.parentRunId") == parent.info.run_id]
    assert len(children) == len(runs) - 1  # every job's run is a child
    return parent, children


def test_multirun_nests_jobs_under_one_parent_run(tmp_path):
    runs = _multirun(tmp_path, "+sweep=scheduled_sampling", "trainer.max_epochs=1")
    parent, children = _parent_and_children(runs, "scheduled_sampling")
    assert parent.data.params["experiment"] == "sagnn,sagnn_no_ss"  # the swept rows
    assert sorted(r.data.tags["curriculum"] for r in children) == ["none", "paper"]
    assert sorted(r.data.tags["experiment"] for r in children) == ["sagnn", "sagnn_no_ss"]
    for child in children:
        tags = child.data.tags
        assert tags["model"] == "sagnn" and tags["scale"] == "smoke" and tags["seed"] == "0"
        assert tags["lambdas"] == "1.0,1.0,1.0,0.5"
        assert tags["git_commit"]
        assert "val/scene_avg_map" in child.data.metrics


@pytest.mark.slow  # about 2 min: five smoke trainings
def test_ablation_sweep_leaves_five_children_under_one_parent(tmp_path):
    """The issue's command: ``python -m pedpnp.train -m +sweep=ablation scale=smoke``."""
    runs = _multirun(tmp_path, "+sweep=ablation", timeout=900)
    _, children = _parent_and_children(runs, "ablation")
    models = ["fcn", "fcn_coordconv", "sagnn", "sagnn_no_s2a", "sagnn_no_scene"]
    assert sorted(r.data.tags["model"] for r in children) == models
    assert all(
        r.info.status == "FINISHED" and "test/scene_avg_map" in r.data.metrics for r in children
    )
