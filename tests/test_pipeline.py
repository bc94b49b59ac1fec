"""The DVC pipeline (dvc.yaml, params.yaml): its variants compose, and `dvc repro` at smoke params
runs end to end, a second `dvc repro` is a no-op, and `dvc metrics show` / `dvc plots show` work."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from hydra import compose, initialize_config_dir

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT.parent / "shared" / "paper" / "paper_tables.csv"


def _params() -> dict:
    return yaml.safe_load((ROOT / "params.yaml").read_text())


def test_every_variant_composes_and_is_in_the_pipeline() -> None:
    params = _params()
    shipped = sorted(p.stem for p in (ROOT / "conf" / "variant").glob("*.yaml"))
    assert sorted(params["variants"]) == shipped  # no variant config left out of the pipeline
    with initialize_config_dir(version_base="1.3", config_dir=str(ROOT / "conf")):
        seen = set()
        for name in params["variants"]:
            cfg = compose("config", overrides=[f"+variant={name}"])
            key = (cfg.model._target_, str(cfg.model), str(cfg.loss), str(cfg.curriculum))
            assert key not in seen, f"variant {name} duplicates another variant's config"
            seen.add(key)
        lam = compose("config", overrides=["+variant=sagnn_w1-1-0.5-1"]).loss.weights
        assert (lam.class_, lam.reg, lam.pred, lam.scene) == (1.0, 1.0, 0.5, 1.0)
        assert compose("config", overrides=["+variant=sagnn_no_ss"]).curriculum.start == 0.0


def _dvc(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    bin_dir = str(Path(sys.executable).parent)
    env = {**os.environ, "PATH": f"{bin_dir}{os.pathsep}{os.environ['PATH']}"}
    env["PEDPNP_MLFLOW_DIR"] = str(cwd)
    return subprocess.run(
        [str(Path(bin_dir) / "dvc"), *args], cwd=cwd, env=env, capture_output=True, text=True
    )


@pytest.mark.skipif(not PAPER.is_file(), reason="needs ../shared/paper/paper_tables.csv")
@pytest.mark.timeout(900)  # 8 trainings + evaluations: ~3 min on 2 cores, more when shared
def test_dvc_repro_at_smoke_params(tmp_path: Path) -> None:
    """The shipped dvc.yaml over a copy of conf/ and src/ with smoke params: 2 variants x 2 seeds."""
    work = tmp_path / "pipe"
    work.mkdir()
    for name in ("dvc.yaml", "conf", "sweeps", "src"):
        src = ROOT / name
        (
            shutil.copytree(src, work / name, symlinks=True)
            if src.is_dir()
            else shutil.copy(src, work)
        )
    params = {**_params(), "scale": "smoke", "epochs": 1, "seeds": [0, 1]}
    params.update(variants=["fcn", "sagnn"], paper_tables=str(PAPER))
    (work / "params.yaml").write_text(yaml.safe_dump(params))
    assert _dvc(["init", "--no-scm", "-q"], work).returncode == 0

    first = _dvc(["repro"], work)
    assert first.returncode == 0, first.stdout[-3000:] + first.stderr[-3000:]
    for variant in ("fcn", "sagnn"):
        for seed in (0, 1):
            metrics = json.loads((work / f"eval/{variant}/seed{seed}/metrics.json").read_text())
            assert metrics["schema"] == "pedpnp.metrics/1" and "scene_avg_map" in metrics
            assert (work / f"runs/{variant}/seed{seed}/model.ckpt").is_file()
    main = (work / "tables" / "main.md").read_text()
    assert "SA-GNN" in main or "sagnn" in main.lower()
    for name in ("main", "ablation", "lambdas", "scheduled_sampling"):
        for ext in ("md", "tex", "csv"):
            assert (work / "tables" / f"{name}.{ext}").is_file()

    import mlflow

    client = mlflow.MlflowClient(tracking_uri=f"sqlite:///{work / 'mlflow.db'}")
    exp = client.get_experiment_by_name("pipeline-smoke")
    tags = sorted(
        (r.data.tags["variant"], r.data.tags["seed"])
        for r in client.search_runs([exp.experiment_id])
    )
    assert tags == [("fcn", "0"), ("fcn", "1"), ("sagnn", "0"), ("sagnn", "1")]

    second = _dvc(["repro"], work)
    assert second.returncode == 0 and "Data and pipelines are up to date" in second.stdout

    shown = _dvc(["metrics", "show", "--json"], work)
    assert shown.returncode == 0 and "sagnn" in shown.stdout
    plots = _dvc(["plots", "show", "-o", str(tmp_path / "plots")], work)
    assert plots.returncode == 0, plots.stderr[-2000:]
    assert (tmp_path / "plots" / "index.html").is_file()
