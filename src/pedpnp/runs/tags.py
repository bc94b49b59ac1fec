"""What a run is called and tagged with in MLflow: the commit, the experiment row, λs, seed, ...

Runs of the paper's tables are picked with ``+experiment=<name>`` (``conf/experiment/``); that name
is the run's ``experiment`` tag (plain runs get their model's name), which
:mod:`pedpnp.report.from_mlflow` and :mod:`pedpnp.report.curves` group by.
"""

from __future__ import annotations

import os
import subprocess
from typing import Any

from omegaconf import DictConfig

from pedpnp.core.paths import REPO_ROOT as REPO

#: The environment variable through which a sweep's parent run id reaches its jobs.
PARENT_ENV = "PEDPNP_MLFLOW_PARENT_RUN"


def git_commit() -> str:
    """The checkout's commit, ``+dirty`` when it has uncommitted changes; ``unknown`` outside git."""
    try:
        sha = subprocess.run(
            ["git", "rev-parse", "--short=12", "HEAD"],
            cwd=REPO,
            capture_output=True,
            text=True,
            check=True,
            timeout=10,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=10,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return sha + ("+dirty" if dirty else "")


def experiment_of(choices: dict[str, Any]) -> str:
    """The run's table row: the ``+experiment=<name>`` choice (``+variant=``, its old spelling,
    still composes through the ``conf/variant`` link), else the model's name."""
    return str(choices.get("experiment") or choices.get("variant") or choices.get("model", "?"))


def run_tags(cfg: DictConfig) -> dict[str, str]:
    """Tags that make runs comparable at a glance: model, experiment, λs, curriculum, seed, scale,
    data, commit, and the parent sweep run when there is one."""
    choices = _choices()
    w = cfg.loss.weights
    tags = {
        "model": str(choices.get("model", "?")),
        "experiment": experiment_of(choices),
        "lambdas": f"{w.class_},{w.reg},{w.pred},{w.scene}",
        "curriculum": str(choices.get("curriculum", "?")),
        "seed": str(cfg.seed),
        "scale": str(choices.get("scale", "?")),
        "data": str(choices.get("data", "?")),
        "git_commit": git_commit(),
    }
    if "sweep" in choices:
        tags["sweep"] = str(choices["sweep"])
    parent = os.environ.get(PARENT_ENV)
    if parent:
        tags["mlflow.parentRunId"] = parent
    return tags


def run_name(cfg: DictConfig) -> str:
    """A readable, unique-enough run name: the experiment and the job's overrides (seeded runs
    would otherwise all get MLflow's same 'random' name)."""
    from hydra.core.hydra_config import HydraConfig

    choices = _choices()
    name = experiment_of(choices) if choices else "run"
    if not HydraConfig.initialized():
        return name
    overrides = HydraConfig.get().job.override_dirname
    return f"{name} {overrides}".strip()[:250]


def _choices() -> dict[str, Any]:
    """Hydra's group choices of the running job (``{}`` outside Hydra)."""
    from hydra.core.hydra_config import HydraConfig

    if not HydraConfig.initialized():
        return {}
    return dict(HydraConfig.get().runtime.choices)
