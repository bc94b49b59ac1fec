"""`python -m pedpnp.evaluate` on a scale=smoke checkpoint writes metrics.json and the PNGs."""

import json
import subprocess
import sys
from pathlib import Path

import mlflow
import pytest
from tests.helpers.runs import run_env

from pedpnp.core.results import SCHEMA, read_bootstrap


@pytest.mark.slow
def test_evaluate_smoke_checkpoint_by_run_id_and_path(tmp_path: Path) -> None:
    env = run_env(tmp_path)
    common = ["scale=smoke", "trainer.enable_progress_bar=false"]
    train = subprocess.run(
        [sys.executable, "-m", "pedpnp.train", *common, f"hydra.run.dir={tmp_path}/train"],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert train.returncode == 0, train.stderr[-3000:]
    client = mlflow.MlflowClient(tracking_uri=f"sqlite:///{tmp_path}/mlflow.db")
    run = client.search_runs([client.get_experiment_by_name("pedpnp").experiment_id])[0]
    run_id = run.info.run_id
    for ckpt, out in ((run_id, "by_run"), (f"{tmp_path}/train/checkpoints/last.ckpt", "by_path")):
        proc = subprocess.run(
            [sys.executable, "-m", "pedpnp.evaluate", f"ckpt={ckpt}", *common,
             f"out_dir={tmp_path / out}", f"hydra.run.dir={tmp_path}/eval_{out}"],
            cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300,
        )  # fmt: skip
        assert proc.returncode == 0, proc.stderr[-3000:]
        metrics = json.loads((tmp_path / out / "metrics.json").read_text())
        assert metrics["schema"] == SCHEMA and metrics["split"] == "test"
        for key in ("scene_avg_map", "scene_ace", "det_ap_0.3", "det_ap_0.5", "motion_nll",
                    "motion_min_rmse_25_step4", "undetected_occupancy", "agg_max_recall"):  # fmt: skip
            assert key in metrics, key
        assert 0.0 <= metrics["scene_avg_map"] <= 1.0
        figs = {p.name for p in (tmp_path / out / "figures").glob("*.png")}
        assert {"pr_scene.png", "reliability.png", "recall_vs_threshold.png", "bev_00.png"} <= figs
        boot = read_bootstrap(tmp_path / out / "bootstrap.npz")  # smoke: 1 test scene
        assert boot["scenes"] == ["scene_200000"] and boot["seed"] == 0
        assert boot["values"]["scene_avg_map"].shape == (200,)  # one scene: every draw is it
        assert boot["values"]["scene_avg_map"] == pytest.approx(metrics["scene_avg_map"], rel=1e-5)
        assert not (tmp_path / out / ".partial").exists()  # the staged set was published

    # the run id's evaluation went into that run; the path's into a new "evaluate" run
    def walk(rid, path=None):
        for f in client.list_artifacts(rid, path):
            yield from walk(rid, f.path) if f.is_dir else [f.path]

    arts = set(walk(run_id))
    assert "evaluation/metrics.json" in arts and "evaluation/figures/bev_00.png" in arts
    assert any(p.startswith("figures/val/") for p in arts)  # figures logged during training
    assert "eval/scene_avg_map" in client.get_run(run_id).data.metrics
    runs = client.search_runs([run.info.experiment_id])
    assert sorted(r.info.run_name == "evaluate" for r in runs) == [False, True]


@pytest.mark.slow
def test_evaluate_repeats_the_training_runs_own_test_for_a_sampling_head(tmp_path: Path) -> None:
    """STGAT draws samples at test time; with the training run's seed reseeding every test batch,
    two evaluations agree with each other and with the training run's own test metrics."""
    env = run_env(tmp_path)
    # a low score threshold keeps many detections, so the samples shape every forecast metric;
    # evaluate is not given the seed: it must take it from the training config
    common = ["scale=smoke", "+experiment=stgat", "seed=3", "detection.score_threshold=0.01",
              "trainer.enable_progress_bar=false"]  # fmt: skip
    train = subprocess.run(
        [sys.executable, "-m", "pedpnp.train", *common, f"hydra.run.dir={tmp_path}/train"],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert train.returncode == 0, train.stderr[-3000:]
    got = []
    for out in ("a", "b"):
        proc = subprocess.run(
            [sys.executable, "-m", "pedpnp.evaluate", f"ckpt={tmp_path}/train/model.ckpt",
             *common[:2], *common[3:], "log_mlflow=false", f"out_dir={tmp_path / out}",
             f"hydra.run.dir={tmp_path}/eval_{out}"],
            cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300,
        )  # fmt: skip
        assert proc.returncode == 0, proc.stderr[-3000:]
        got.append(json.loads((tmp_path / out / "metrics.json").read_text()))
    trained = json.loads((tmp_path / "train" / "metrics.json").read_text())
    assert got[0]["agg_avg_map"] is not None and got[0]["agg_avg_map"] > 0  # samples reached P_agg
    meta = {"ckpt", "run_id", "num_frames"}
    numbers = {k for k, v in got[0].items() if isinstance(v, float) and k not in meta}
    assert len(numbers) > 25  # detection, scene and P_agg numbers at least
    for key in sorted(numbers):
        assert got[0][key] == got[1][key], key
        assert got[0][key] == trained[key], key
