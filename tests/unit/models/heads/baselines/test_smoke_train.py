"""End to end: `python -m pedpnp.train model=<baseline> scale=smoke` finishes for every baseline."""

import subprocess
import sys

import pytest
from tests.helpers.runs import run_env

BASELINES = ["spagnn", "multipath", "drfnet", "stgat", "social_stgcnn"]


@pytest.mark.slow
@pytest.mark.parametrize("name", BASELINES)
def test_smoke_training_runs(name, tmp_path):
    env = run_env(tmp_path)
    proc = subprocess.run(
        [sys.executable, "-m", "pedpnp.train", f"model={name}", "scale=smoke"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
