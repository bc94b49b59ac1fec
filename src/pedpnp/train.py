"""``python -m pedpnp.train``: compose the config, fit, validate, test, return the optimised metric.

Hydra composes ``conf/config.yaml`` with the groups ``data model backbone loss curriculum trainer
logger scale``; any key can be overridden on the command line, and ``-m`` runs a multirun sweep.
The return value is the best validation value of ``optimized_metric`` (for sweepers).
"""

from __future__ import annotations

import logging
import math
import shutil
import sys
from pathlib import Path
from typing import Any

import hydra
import lightning as L
from hydra import compose, initialize_config_dir
from hydra.core.hydra_config import HydraConfig
from hydra.errors import (
    ConfigCompositionException,
    InstantiationException,
    MissingConfigException,
    OverrideParseException,
)
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

from pedpnp.config import ConfigError, check_config
from pedpnp.geometry import BEVGrid
from pedpnp.lit.module import PnPModule
from pedpnp.tracking import run_name, run_tags

log = logging.getLogger(__name__)
CONF_DIR = Path(__file__).resolve().parents[2] / "conf"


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
        metrics=OmegaConf.to_container(cfg.metrics, resolve=True),
    )
    if module.scene_grid != datamodule.scene_grid:
        raise ValueError(
            f"scene grid mismatch: backbone stride gives {module.scene_grid}, data.scene_stride "
            f"gives {datamodule.scene_grid}; set data.scene_stride to the backbone's stride (4)"
        )
    return datamodule, module


def write_outputs(
    out_dir: Path, checkpoint: L.pytorch.callbacks.ModelCheckpoint, module: PnPModule, run_id: str
) -> None:
    """The run's fixed-name outputs (what the DVC ``train`` stage declares): ``model.ckpt``, a
    copy of the checkpoint that was tested (best, else last), and ``metrics.json``, the test
    metrics in :mod:`pedpnp.evaluate`'s schema."""
    from pedpnp.evaluate import write_metrics

    source = checkpoint.best_model_path or checkpoint.last_model_path
    if source:
        tmp = out_dir / "model.ckpt.tmp"
        shutil.copyfile(source, tmp)
        tmp.replace(out_dir / "model.ckpt")
    result = module.results.get("test")
    if result is not None:
        meta = {
            "split": "test",
            "ckpt": source,
            "run_id": run_id,
            "num_steps": module.num_steps,
            "dt": module.metric_cfg.get("dt"),
            "recall_point": module.metric_cfg["recall_point"],
        }
        write_metrics(out_dir / "metrics.json", meta, result["scalars"])


def run(cfg: DictConfig) -> float:
    """Fit, validate and test as ``cfg`` says; returns the best ``cfg.optimized_metric``."""
    L.seed_everything(cfg.seed, workers=True)
    out_dir = Path(HydraConfig.get().runtime.output_dir)
    try:
        datamodule, module = build(cfg)
    except (ValueError, InstantiationException) as err:  # constructors validate their ranges
        cause = err.__cause__ if isinstance(err, InstantiationException) and err.__cause__ else err
        where = getattr(err, "full_key", None)
        log.error("config error: %s%s", f"{where}: " if where else "", cause)
        sys.exit(2)
    logger = instantiate(cfg.logger, tags=run_tags(cfg), run_name=run_name(cfg))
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
    if trainer.is_global_zero:
        write_outputs(out_dir, checkpoint, module, logger.run_id)
    value = float(best) if best is not None else float("nan")
    if math.isnan(value):
        value = float(trainer.callback_metrics.get(cfg.optimized_metric, float("nan")))
    log.info("%s = %.4f (run %s)", cfg.optimized_metric, value, logger.run_id)
    return value


@hydra.main(version_base="1.3", config_path="../../conf", config_name="config")
def main(cfg: DictConfig) -> float:
    try:
        check_config(cfg)
    except ConfigError as err:
        log.error("config error: %s", err)
        sys.exit(2)
    return run(cfg)


def cli() -> None:
    """Entry point: composition errors (unknown option, key or override) exit with status 2 and
    one message, like every other config error; then Hydra runs as usual."""
    args = sys.argv[1:]
    if not any(a.startswith("-") for a in args):  # a single run (sweeps compose per job)
        try:
            with initialize_config_dir(version_base="1.3", config_dir=str(CONF_DIR)):
                compose("config", overrides=args)
        except (ConfigCompositionException, MissingConfigException, OverrideParseException) as err:
            print(f"config error: {err}", file=sys.stderr)
            sys.exit(2)
    main()


if __name__ == "__main__":
    cli()
