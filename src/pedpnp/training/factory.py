"""Assembling a run from its config: the datamodule and the LightningModule ``cfg`` describes.

The one place that turns the composed config into objects, so that ``pedpnp.train``,
``pedpnp.evaluate``, the benchmarks and the tests build models the same way. The module gets plain
values only (:func:`module_hparams`), which it saves with every checkpoint.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import lightning as L
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

from pedpnp.core.geometry import BEVGrid
from pedpnp.training.module import PnPModule


def _plain(node: Any) -> Any:
    """A config node as resolved Python containers."""
    return OmegaConf.to_container(node, resolve=True) if OmegaConf.is_config(node) else node


def module_hparams(
    cfg: DictConfig, input_grid: BEVGrid, lidar_channels: int, map_channels: int, num_steps: int
) -> dict[str, Any]:
    """The :class:`PnPModule` arguments of ``cfg`` for data of ``input_grid``, channels and
    steps (:func:`build`: the datamodule's): dicts, numbers, strings."""
    a = cfg.actor_grid
    actor_grid = BEVGrid.centred(a.height, a.width, a.resolution, a.offset_x)
    return {
        "backbone": _plain(cfg.backbone),
        "model": _plain(cfg.model),
        "input_grid": dataclasses.asdict(input_grid),
        "actor_grid": dataclasses.asdict(actor_grid),
        "lidar_channels": int(lidar_channels),
        "map_channels": int(map_channels),
        "num_steps": int(num_steps),
        "detection": _plain(cfg.detection),
        "loss": _plain(cfg.loss),
        "curriculum": _plain(cfg.curriculum),
        "lr": float(cfg.optim.lr),
        "optim": {k: v for k, v in _plain(cfg.optim).items() if k != "lr"},
        "scheduler": _plain(cfg.scheduler) if cfg.get("scheduler") is not None else None,
        "match_radius": float(cfg.match_radius),
        "metrics": _plain(cfg.metrics),
        "nan_policy": str(cfg.nan_policy),
        "seed": int(cfg.seed),
    }


def build(cfg: DictConfig) -> tuple[L.LightningDataModule, PnPModule]:
    """The datamodule and the LightningModule described by ``cfg``."""
    datamodule = instantiate(cfg.data)
    if hasattr(datamodule, "seed"):  # the training order is a function of (seed, epoch)
        datamodule.seed = int(cfg.seed)
    module = PnPModule(
        **module_hparams(
            cfg,
            datamodule.input_grid,
            datamodule.voxelizer.channels,
            datamodule.map_channels,
            datamodule.num_steps,
        )
    )
    if module.scene_grid != datamodule.scene_grid:
        raise ValueError(
            f"scene grid mismatch: backbone stride gives {module.scene_grid}, data.scene_stride "
            f"gives {datamodule.scene_grid}; set data.scene_stride to the backbone's stride (4)"
        )
    return datamodule, module
