"""``python -m pedpnp.train``: compose the config, fit, validate, test, return the optimised metric.

Hydra composes ``conf/config.yaml`` with the groups ``data model backbone loss curriculum trainer
logger scale``; any key can be overridden on the command line, and ``-m`` runs a multirun sweep.
The return value is the best validation value of ``optimized_metric`` (for sweepers).
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any

import hydra
import lightning as L
from hydra.core.hydra_config import HydraConfig
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

from pedpnp.geometry import BEVGrid
from pedpnp.lit.module import PnPModule

log = logging.getLogger(__name__)


def flatten(cfg: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"a": {"b": 1}}`` -> ``{"a.b": 1}`` (MLflow params are flat)."""
    out: dict[str, Any] = {}
    for key, value in cfg.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(flatten(value, f"{name}."))
        else:
            out[name] = value
    return out


def build(cfg: DictConfig) -> tuple[L.LightningDataModule, PnPModule]:
    """The datamodule and the LightningModule described by ``cfg``."""
    datamodule = instantiate(cfg.data)
    a = cfg.actor_grid
    actor_grid = BEVGrid.centred(a.height, a.width, a.resolution, a.offset_x)
    module = PnPModule(
        backbone=instantiate(cfg.backbone),
        head=instantiate(cfg.model),
        input_grid=datamodule.input_grid,
        actor_grid=actor_grid,
        lidar_channels=datamodule.voxelizer.channels,
        map_channels=datamodule.map_channels,
        num_steps=datamodule.num_steps,
        detection=OmegaConf.to_container(cfg.detection, resolve=True),
        loss=instantiate(cfg.loss.weights),
        curriculum=instantiate(cfg.curriculum),
        lr=cfg.optim.lr,
        match_radius=cfg.match_radius,
        hard_negative_ratio=cfg.loss.hard_negative_ratio,
        ap_thresholds=tuple(cfg.metrics.ap_thresholds),
    )
    if module.scene_grid != datamodule.scene_grid:
        raise ValueError(
            f"scene grid mismatch: backbone stride gives {module.scene_grid}, data.scene_stride "
            f"gives {datamodule.scene_grid}; set data.scene_stride to the backbone's stride (4)"
        )
    return datamodule, module


def run(cfg: DictConfig) -> float:
    """Fit, validate and test as ``cfg`` says; returns the best ``cfg.optimized_metric``."""
    L.seed_everything(cfg.seed, workers=True)
    out_dir = Path(HydraConfig.get().runtime.output_dir)
    datamodule, module = build(cfg)
    logger = instantiate(cfg.logger)
    logger.log_hyperparams(flatten(OmegaConf.to_container(cfg, resolve=True)))
    config_path = out_dir / "config.yaml"
    config_path.write_text(OmegaConf.to_yaml(cfg, resolve=True))
    logger.experiment.log_artifact(logger.run_id, str(config_path))

    checkpoint = L.pytorch.callbacks.ModelCheckpoint(
        dirpath=out_dir / "checkpoints",
        monitor=cfg.optimized_metric,
        mode=cfg.optimized_mode,
        save_last=True,
    )
    trainer = instantiate(cfg.trainer, logger=logger, callbacks=[checkpoint])
    trainer.fit(module, datamodule=datamodule)
    best = checkpoint.best_model_score
    ckpt = "best" if checkpoint.best_model_path else None
    trainer.test(module, datamodule=datamodule, ckpt_path=ckpt)
    value = float(best) if best is not None else float("nan")
    if math.isnan(value):
        value = float(trainer.callback_metrics.get(cfg.optimized_metric, float("nan")))
    log.info("%s = %.4f (run %s)", cfg.optimized_metric, value, logger.run_id)
    return value


@hydra.main(version_base="1.3", config_path="../../conf", config_name="config")
def main(cfg: DictConfig) -> float:
    return run(cfg)


if __name__ == "__main__":
    main()
