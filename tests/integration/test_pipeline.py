"""The DVC pipeline (dvc.yaml, params.yaml): `dvc repro` at smoke params runs end to end, a second
`dvc repro` is a no-op, and `dvc metrics show` / `dvc plots show` work. (That params.yaml's
experiments exist and are the tables' rows: tests/unit/runs/test_experiments.py.)"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from tests.helpers.paths import ROOT


def _params() -> dict:
    return yaml.safe_load((ROOT / "params.yaml").read_text())


def _dvc(args: list[str], cwd: Path, **env_extra: str) -> subprocess.CompletedProcess:
    bin_dir = str(Path(sys.executable).parent)
    env = {**os.environ, "PATH": f"{bin_dir}{os.pathsep}{os.environ['PATH']}", **env_extra}
    env["PEDPNP_MLFLOW_DIR"] = str(cwd)
    return subprocess.run(
        [str(Path(bin_dir) / "dvc"), *args], cwd=cwd, env=env, capture_output=True, text=True
    )


def _pipeline_copy(work: Path, **overrides: object) -> Path:
    """The shipped dvc.yaml over a copy of conf/ and src/ in ``work``, ``params`` over
    params.yaml's, ``dvc init``-ed."""
    work.mkdir()
    for name in ("dvc.yaml", "conf", "sweeps", "src"):
        src = ROOT / name
        (
            shutil.copytree(src, work / name, symlinks=True)
            if src.is_dir()
            else shutil.copy(src, work)
        )
    (work / "params.yaml").write_text(yaml.safe_dump({**_params(), **overrides}))
    assert _dvc(["init", "--no-scm", "-q"], work).returncode == 0
    return work


@pytest.mark.timeout(900)  # 8 trainings + evaluations: ~3 min on 2 cores, more when shared
def test_dvc_repro_at_smoke_params(tmp_path: Path) -> None:
    """The shipped dvc.yaml over a copy of conf/ and src/ with smoke params: 2 experiments x 2 seeds."""
    work = _pipeline_copy(
        tmp_path / "pipe",
        scale="smoke",
        epochs=1,
        seeds=[0, 1],
        experiments=["fcn", "sagnn"],
        more_seeds=[0],
        more_experiments=["sagnn_no_ss"],
    )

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
    exp = client.get_experiment_by_name("pipeline-simtown-smoke")
    tags = sorted(
        (r.data.tags["experiment"], r.data.tags["seed"])
        for r in client.search_runs([exp.experiment_id])
    )
    assert tags == [
        ("fcn", "0"),
        ("fcn", "1"),
        ("sagnn", "0"),
        ("sagnn", "1"),
        ("sagnn_no_ss", "0"),
    ]
    assert (work / "eval/sagnn_no_ss/seed0/metrics.json").is_file()  # the train_more stage ran

    second = _dvc(["repro"], work)
    assert second.returncode == 0 and "Data and pipelines are up to date" in second.stdout

    shown = _dvc(["metrics", "show", "--json"], work)
    assert shown.returncode == 0 and "sagnn" in shown.stdout
    plots = _dvc(["plots", "show", "-o", str(tmp_path / "plots")], work)
    assert plots.returncode == 0, plots.stderr[-2000:]
    assert (tmp_path / "plots" / "index.html").is_file()


@pytest.mark.slow  # about 2 min: the nuScenes fixture, 2 trainings and evaluations
def test_dvc_repro_on_nuscenes_gives_the_nuscenes_tables(tmp_path: Path) -> None:
    """``data: nuscenes`` runs the same stages on a nuScenes copy (the tiny fixture database) and
    the tables stage writes the supplement's comparison and detection AP at 0.5/1/2/4 m, with the
    paper's nuScenes numbers as the reference block."""
    from tests.helpers.nuscenes_fixture import write_tiny_nuscenes

    root = write_tiny_nuscenes(tmp_path / "nuscenes")
    work = _pipeline_copy(
        tmp_path / "pipe",
        data="nuscenes",
        scale="smoke",
        epochs=1,
        seeds=[0],
        experiments=["fcn", "sagnn"],
        more_experiments=[],
    )
    run = _dvc(["repro"], work, PEDPNP_NUSCENES_ROOT=str(root))
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    assert sorted(p.name for p in (work / "tables").glob("*.md")) == [
        "detection.md",
        "main.md",
        "mechanism.md",
    ]
    main = (work / "tables" / "main.md").read_text()
    assert "[nuScenes]" in main and "| 19.74 |" in main  # the paper's nuScenes SA-GNN Avg. mAP
    det = (work / "tables" / "detection.md").read_text().splitlines()
    header = next(line for line in det if line.startswith("| Model"))
    assert [h.strip() for h in header.split("|")[4:8]] == ["AP@0.5m", "AP@1m", "AP@2m", "AP@4m"]
    ours = next(line for line in det if line.startswith("| SA-GNN (Ours)"))
    cells = [c.strip() for c in ours.split("|")[1:-1]]
    assert cells[1:3] == ["sagnn", "1"] and cells[-4:] == ["72.10", "72.70", "73.10", "73.90"]
    aps = [float(c) for c in cells[3:7]]
    assert all(0.0 <= a <= 100.0 for a in aps) and aps == sorted(aps)  # AP grows with distance
    evaluated = json.loads((work / "eval" / "sagnn" / "seed0" / "metrics.json").read_text())
    assert {"det_ap_0.5", "det_ap_1", "det_ap_2", "det_ap_4"} <= set(evaluated)


@pytest.mark.slow  # about 90 s: the smoke data, a train stage killed after its first epoch, resumed
@pytest.mark.timeout(900)
def test_dvc_repro_after_a_killed_train_stage_resumes_it(tmp_path: Path) -> None:
    """v01: the train stage's folder persists (``persist: true``) and its command passes
    ``resume=auto``, so ``dvc repro`` after a SIGKILL continues the run from its ``last.ckpt`` in
    the same MLflow run, which ends FINISHED; a third ``dvc repro`` has nothing to do."""
    import signal
    import time

    import mlflow
    import torch

    from pedpnp.runs.resume import RUN_LOCK

    work = _pipeline_copy(
        tmp_path / "pipe", scale="smoke", epochs=3, seeds=[0], experiments=["fcn"],
        more_experiments=[],
    )  # fmt: skip
    run = work / "runs" / "fcn" / "seed0"
    last, lock = run / "checkpoints" / "last.ckpt", run / RUN_LOCK
    bin_dir = str(Path(sys.executable).parent)
    env = {**os.environ, "PATH": f"{bin_dir}{os.pathsep}{os.environ['PATH']}"}
    env["PEDPNP_MLFLOW_DIR"] = str(work)
    with open(tmp_path / "first.log", "w") as out:
        first = subprocess.Popen(
            [str(Path(bin_dir) / "dvc"), "repro", "train@fcn-0"], cwd=work, env=env,
            stdout=out, stderr=subprocess.STDOUT,
        )  # fmt: skip
    step, deadline = 0, time.monotonic() + 600
    while step == 0 and first.poll() is None and time.monotonic() < deadline:
        time.sleep(0.2)
        try:
            step = int(torch.load(last, map_location="cpu", weights_only=True)["global_step"])
            pid = int(json.loads(lock.read_text())["pid"])
        except (OSError, RuntimeError, EOFError, ValueError, KeyError):
            step = 0
    assert step > 0, (tmp_path / "first.log").read_text()[-3000:]
    os.kill(pid, signal.SIGKILL)  # the train process, as an OOM killer or a node loss would
    assert first.wait(timeout=120) != 0
    assert last.is_file()

    second = _dvc(["repro", "train@fcn-0"], work)
    said = second.stdout + second.stderr
    assert second.returncode == 0, said[-4000:]
    assert "holds this config's unfinished run" in said and "resuming MLflow run" in said, said
    assert "Restored all states from the checkpoint" in said
    client = mlflow.MlflowClient(tracking_uri=f"sqlite:///{work / 'mlflow.db'}")
    exp = client.get_experiment_by_name("pipeline-simtown-smoke")
    (only,) = client.search_runs([exp.experiment_id])
    assert only.info.status == "FINISHED" and (run / "model.ckpt").is_file()
    assert not (run / "metrics.json").exists()  # test=false: the evaluate stage tests it
    assert json.loads((run / "pedpnp_run.json").read_text())["tested"] is False
    losses = client.get_metric_history(only.info.run_id, "train/loss")
    by_step: dict[int, set[float]] = {}
    for m in losses:
        by_step.setdefault(m.step, set()).add(m.value)
    assert by_step and all(len(v) == 1 for v in by_step.values())  # a step redone: same loss
    assert not list(run.parent.glob("seed0.replaced-*"))

    third = _dvc(["repro", "train@fcn-0"], work)
    assert third.returncode == 0 and "up to date" in third.stdout, third.stdout[-2000:]
