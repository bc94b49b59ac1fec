"""Multi-process training: a 2-process CPU DDP run (gloo, ``trainer=ddp_spawn``) end to end, its
metrics equal to a 1-process evaluation of the same checkpoint, and the DDP config errors."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from pathlib import Path

import mlflow
import pytest
from tests.helpers.config import compose_config
from tests.helpers.paths import CONF
from tests.helpers.runs import run_env
from torch import nn

from pedpnp.runs.config_check import ConfigError, check_config
from pedpnp.training.factory import build

# 3 frames per scene: the 3 test frames split 2 + 1 over the ranks, so a sampler that pads with a
# repeated frame (Lightning's default) or a metric state that is not reduced changes the numbers.
DDP_ARGS = [
    "scale=smoke",
    "trainer=ddp_spawn",
    "trainer.devices=2",
    "trainer.accelerator=cpu",
    "trainer.max_epochs=1",
    "trainer.enable_progress_bar=false",
    "data.sim.frames_per_scene=3",
]


def _env(root: Path) -> dict[str, str]:
    return run_env(root)


@pytest.fixture(scope="module")
def ddp_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, float]:
    root = tmp_path_factory.mktemp("ddp")
    t0 = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-m", "pedpnp.train", *DDP_ARGS],
        cwd=root,
        env=_env(root),
        capture_output=True,
        text=True,
        timeout=400,
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    return root, time.perf_counter() - t0


@pytest.mark.slow  # ~2 min on the shared 2-core machine (one DDP run for all three)
def test_ddp_spawn_logs_one_finished_mlflow_run(ddp_run):
    root, elapsed = ddp_run
    print(f"2-process DDP scale=smoke run: {elapsed:.1f} s")
    client = mlflow.MlflowClient(tracking_uri=f"sqlite:///{root}/mlflow.db")
    runs = client.search_runs([client.get_experiment_by_name("pedpnp").experiment_id])
    assert len(runs) == 1, [r.info.run_name for r in runs]  # rank 1 opened no run of its own
    run = runs[0]
    assert run.info.status == "FINISHED"
    assert run.data.params["trainer.devices"] == "2"
    for key in ("val/scene_avg_map", "val/det_ap_0.5", "test/scene_avg_map", "test/motion_nll"):
        assert key in run.data.metrics, key
    assert len(client.get_metric_history(run.info.run_id, "val/scene_avg_map")) == 1  # not 2
    assert "config.yaml" in {a.path for a in client.list_artifacts(run.info.run_id)}


@pytest.mark.slow  # ~2 min on the shared 2-core machine (one DDP run for all three)
def test_ddp_spawn_writes_outputs_once(ddp_run):
    root, _ = ddp_run
    (out,) = [p for p in (root / "outputs").iterdir() if p.is_dir()]  # one output folder
    assert (out / "model.ckpt").is_file() and (out / "config.yaml").is_file()
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["split"] == "test" and metrics["run_id"]
    assert 0.0 <= metrics["scene_avg_map"] <= 1.0
    assert sorted(p.name for p in root.rglob("metrics.json")) == ["metrics.json"]
    assert not list(root.rglob("*.tmp"))


@pytest.mark.slow  # ~2 min on the shared 2-core machine (one DDP run for all three)
def test_ddp_test_metrics_equal_one_process_evaluation(ddp_run, tmp_path):
    """The test metrics of 2 ranks (states reduced by torchmetrics) are those of 1 process."""
    root, _ = ddp_run
    (out,) = [p for p in (root / "outputs").iterdir() if p.is_dir()]
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "pedpnp.evaluate",
            f"ckpt={out / 'model.ckpt'}",
            *[a for a in DDP_ARGS if not a.startswith("trainer")],
            "log_mlflow=false",
            f"out_dir={tmp_path}",
        ],
        cwd=root,
        env=_env(root),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    ddp = json.loads((out / "metrics.json").read_text())
    one = json.loads((tmp_path / "metrics.json").read_text())
    assert one["num_frames"] == 3
    meta = {"schema", "split", "ckpt", "run_id", "num_frames", "num_steps", "dt", "recall_point"}
    keys = sorted(set(one) - meta)
    assert set(ddp) - meta == set(keys)
    # the counts would differ with a padded sampler or an unreduced state
    assert one["scene_base_rate"] > 0 and one["undetected_count"] > 0
    for key in keys:
        a, b = ddp[key], one[key]
        if a is None or b is None:  # NaN is written as null
            assert a is None and b is None, key
        else:
            assert math.isclose(a, b, rel_tol=1e-4, abs_tol=1e-5), (key, a, b)


@pytest.mark.slow  # ~1.5 min: a killed 2-process run and its resume
def test_ddp_spawn_killed_offline_then_resumed_ends_as_the_uninterrupted_run(ddp_run, tmp_path):
    """A 2-process run started while MLflow is unreachable, SIGKILLed after its first optimiser
    step (no rank left behind), then ``resume=auto`` in its folder (the DVC stage's mode) while
    MLflow is still down: it continues from ``last.ckpt`` offline, without Lightning's "not
    resumable" warning, and its test metrics are those of the uninterrupted DDP run."""
    import os
    import signal

    import torch

    root, _ = ddp_run
    (ref,) = [p for p in (root / "outputs").iterdir() if p.is_dir()]
    ml = tmp_path / "ml"
    ml.write_text("")  # the store's folder is a file: MLflow cannot open it
    env = {**_env(tmp_path), "PEDPNP_MLFLOW_DIR": str(ml), "PEDPNP_CACHE": str(root / "cache")}
    out = tmp_path / "run"
    args = [sys.executable, "-m", "pedpnp.train", *DDP_ARGS, "ckpt_every_n_steps=1"]
    args += [f"hydra.run.dir={out}", "resume=auto"]
    with open(tmp_path / "first.log", "w") as log:
        first = subprocess.Popen(args, cwd=tmp_path, env=env, stdout=log, stderr=subprocess.STDOUT)
    last, step, t0 = out / "checkpoints" / "last.ckpt", 0, time.monotonic()
    while step < 1 and first.poll() is None and time.monotonic() - t0 < 300:
        time.sleep(0.2)
        try:
            step = int(torch.load(last, map_location="cpu", weights_only=True)["global_step"])
        except (OSError, RuntimeError, EOFError, KeyError):
            step = 0
    assert step >= 1, (tmp_path / "first.log").read_text()[-3000:]
    first.send_signal(signal.SIGKILL)
    first.wait(timeout=30)
    time.sleep(3)
    mine = [c for c in Path("/proc").glob("[0-9]*/cmdline") if str(out).encode() in c.read_bytes()]
    assert mine == []  # no rank left running
    assert os.path.exists(out / "mlflow_offline.jsonl")

    resumed = subprocess.run(args, cwd=tmp_path, env=env, capture_output=True, text=True,
                             timeout=400)  # fmt: skip
    said = resumed.stdout + resumed.stderr
    assert resumed.returncode == 0, said[-4000:]
    assert "holds this config's unfinished run" in said and "Restored all states" in said
    assert "ended before the epoch ended" not in said  # the order is resumable, on every rank
    a, b = (json.loads((d / "metrics.json").read_text()) for d in (out, ref))
    meta = {"schema", "ckpt", "run_id"}
    assert {k: v for k, v in a.items() if k not in meta} == {
        k: v for k, v in b.items() if k not in meta
    }


def _cfg(*overrides: str):
    return compose_config(*overrides)


def test_ddp_configs_compose_and_one_process_is_refused():
    cfg = _cfg("trainer=ddp", "trainer.accelerator=cpu")
    assert cfg.trainer.strategy == "ddp_find_unused_parameters_true"
    assert cfg.trainer.sync_batchnorm is True
    check_config(cfg)  # 2 CPU processes, a single run: fine
    spawn = _cfg("trainer=ddp_spawn")
    assert spawn.trainer.strategy._target_ == "pedpnp.training.distributed.SpawnDDPStrategy"
    assert spawn.trainer.strategy.find_unused_parameters is True
    assert spawn.trainer.max_epochs == 10  # inherits trainer/default
    for overrides in (
        ("trainer=ddp", "trainer.devices=1"),
        ("trainer=ddp_spawn", "trainer.devices=1"),
    ):
        with pytest.raises(ConfigError, match=r"trainer\.devices = 1: DDP needs at least 2"):
            check_config(_cfg(*overrides, "trainer.accelerator=cpu"))


def test_ddp_without_gpus_is_one_clear_error():
    import torch

    if torch.cuda.device_count() >= 2:
        pytest.skip("this machine has the GPUs trainer=ddp asks for")
    with pytest.raises(ConfigError, match=r"trainer=ddp needs 2 CUDA GPUs per node"):
        check_config(_cfg("trainer=ddp"))


def test_ddp_in_a_local_multirun_exits_with_one_message(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "pedpnp.train", "-m", "trainer=ddp", "trainer.accelerator=cpu"],
        cwd=tmp_path,
        env=_env(tmp_path),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2, proc.stderr[-3000:]
    assert "re-launches the command per rank" in proc.stderr + proc.stdout
    assert not (tmp_path / "cache").exists()  # stopped before any data was generated


MODELS = sorted(p.stem for p in (CONF / "model").glob("*.yaml") if not p.stem.startswith("_"))


@pytest.mark.parametrize("model", MODELS)
def test_no_batchnorm_so_sync_batchnorm_is_moot(model):
    _, module = build(_cfg("scale=smoke", f"model={model}"))
    norms = {
        type(m).__name__ for m in module.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)
    }
    assert not norms, f"{model} has {norms}: trainer=ddp's sync_batchnorm now matters"
    assert any(isinstance(m, nn.GroupNorm) for m in module.modules())
