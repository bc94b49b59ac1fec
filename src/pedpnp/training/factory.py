"""Assembling a run from its config: the datamodule and the LightningModule ``cfg`` describes.

The one place that turns the composed config into objects, so that ``pedpnp.train``,
``pedpnp.evaluate``, the benchmarks and the tests build models the same way.
"""

from __future__ import annotations

import lightning as L
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

from pedpnp.core.geometry import BEVGrid
from pedpnp.training.module import PnPModule


def build(cfg: DictConfig) -> tuple[L.LightningDataModule, PnPModule]:
    """The datamodule and the LightningModule described by ``cfg``."""
    datamodule = instantiate(cfg.data)
    if hasattr(datamodule, "seed"):  # the training order is a function of (seed, epoch)
        datamodule.seed = int(cfg.seed)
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
        metrics=OmegaConf.to_container(cfg.metrics, resolve=True),
        nan_policy=cfg.get("nan_policy", "stop"),
        loss_reduction=cfg.loss.get("reduction", "mean"),
    )
    if module.scene_grid != datamodule.scene_grid:
        raise ValueError(
            f"scene grid mismatch: backbone stride gives {module.scene_grid}, data.scene_stride "
            f"gives {datamodule.scene_grid}; set data.scene_stride to the backbone's stride (4)"
        )
    return datamodule, module
