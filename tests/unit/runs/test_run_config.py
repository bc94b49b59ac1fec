"""The run's bookkeeping is configuration: callbacks, paths and the logger are YAML entries."""

from __future__ import annotations

from pathlib import Path

import pytest
from lightning.pytorch.callbacks import ModelCheckpoint
from lightning.pytorch.loggers import CSVLogger
from omegaconf import OmegaConf
from tests.helpers.config import compose_config

from pedpnp.cli.train import make_callbacks, make_logger
from pedpnp.runs.logger import ResilientMLFlowLogger
from pedpnp.runs.resume import config_hash
from pedpnp.training.callbacks import ActorGridCheck, FigureLogger, ResumeCheckpoint, StepSeeds


def composed(tmp_path: Path, *overrides: str, out: str = "run"):
    paths = [f"paths.output_dir={tmp_path}/{out}", f"paths.root_dir={tmp_path}"]
    return compose_config("scale=smoke", *paths, *overrides)


def test_default_callbacks_resume_and_keep_the_best(tmp_path: Path) -> None:
    cfg = composed(tmp_path, "ckpt_every_n_steps=7", "seed=3")
    seeds, periodic, best, figures, grid = make_callbacks(cfg)
    assert isinstance(seeds, StepSeeds) and isinstance(periodic, ResumeCheckpoint)
    assert periodic.last_path == tmp_path / "run" / "checkpoints" / "last.ckpt"
    assert periodic.every_n_steps == 7
    assert isinstance(best, ModelCheckpoint) and best.monitor == cfg.optimized_metric
    assert isinstance(figures, FigureLogger) and isinstance(grid, ActorGridCheck)
    assert best.mode == "max" and best.save_last and Path(best.dirpath) == periodic.dirpath
    assert make_callbacks(composed(tmp_path, "callbacks=none")) == []
    assert len(make_callbacks(composed(tmp_path, "callbacks.step_seeds=null"))) == 4


def test_loggers_are_their_yaml_targets(tmp_path: Path) -> None:
    cfg = composed(tmp_path)
    assert cfg.logger._target_ == "pedpnp.runs.logger.ResilientMLFlowLogger"
    assert cfg.logger.tracking_uri == f"sqlite:///{tmp_path}/mlflow.db"
    assert cfg.logger.fallback_dir == f"{tmp_path}/run"
    logger = make_logger(cfg, tmp_path / "run", None, "0" * 16)
    assert isinstance(logger, ResilientMLFlowLogger) and logger.fallback_dir == tmp_path / "run"
    assert logger.tags["pedpnp.config_hash"] == "0" * 16
    csv = make_logger(composed(tmp_path, "logger=csv"), tmp_path / "run", None, "0" * 16)
    assert isinstance(csv, CSVLogger) and Path(csv.save_dir) == tmp_path / "run"
    # no logger: `~logger` (Hydra cannot take `logger=null` for a group)
    assert make_logger(composed(tmp_path, "~logger"), tmp_path / "run", None, "") is None


def test_config_hash_ignores_where_a_run_writes(tmp_path: Path) -> None:
    a = composed(tmp_path)
    b = composed(tmp_path, "callbacks=none", "resume=true", out="elsewhere")
    assert config_hash(a) == config_hash(b)
    assert config_hash(a) != config_hash(composed(tmp_path, "seed=1"))


@pytest.mark.parametrize("what", ["optim", "grid"])
def test_blocks_are_typed_by_the_schema(tmp_path: Path, what: str) -> None:
    from pedpnp.runs import schema

    node = composed(tmp_path)[what]
    cls = schema.BLOCKS[what]
    assert set(node) == {f.name for f in cls.__dataclass_fields__.values()}
    cls(**OmegaConf.to_container(node, resolve=True))  # the shipped values pass the ranges


@pytest.mark.parametrize(("data", "dt"), [("simtown", 0.5), ("ucy", 0.4), ("nuscenes", 0.5)])
def test_the_metrics_step_length_is_the_datas_frame_spec(data: str, dt: float) -> None:
    """metrics.json's dt, the figures' time axis and the MLflow param come from data.spec.dt:
    UCY's 0.4 s annotation step, not the scale's 0.5 s."""
    cfg = compose_config("scale=cpu", f"data={data}")
    assert cfg.metrics.dt == cfg.data.spec.dt == pytest.approx(dt)
    assert compose_config("scale=cpu", f"data={data}", "data.spec.dt=0.3").metrics.dt == 0.3
