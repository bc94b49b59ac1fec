"""Checkpoints of :class:`~pedpnp.training.module.PnPModule`: the legacy format and its upgrade.

A checkpoint of today carries ``hyper_parameters`` (the module's plain constructor arguments) and
the network's weights under ``net.`` (:class:`~pedpnp.models.pnp.PnPNet`), so
``PnPModule.load_from_checkpoint(path)`` rebuilds the module on its own. Checkpoints written
before (legacy) hold no hyper-parameters and name the weights ``backbone.…``, ``detector.…``,
``head.…`` and ``op_threshold``; their run's ``config.yaml`` (beside ``model.ckpt``) describes the
network (with the input channels the weights show). :func:`upgrade_checkpoint` turns such a pair into a current checkpoint, with the same
weights, so that it evaluates exactly as before.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from pedpnp.core.checkpoint_file import load_checkpoint, save_checkpoint
from pedpnp.core.geometry import BEVGrid
from pedpnp.training.factory import module_hparams

log = logging.getLogger(__name__)

HPARAMS_KEY = "hyper_parameters"
#: the top-level modules of the legacy layout, now under ``net.``
LEGACY_ROOTS = ("backbone", "detector", "head", "op_threshold")
#: ``_target_`` module prefixes of configs written before the package layout moved them
MOVED_TARGETS = {
    "pedpnp.models.sagnn.": "pedpnp.models.heads.sagnn.",
    "pedpnp.models.baselines.": "pedpnp.models.heads.baselines.",
    "pedpnp.losses.": "pedpnp.training.losses.",
    "pedpnp.lit.": "pedpnp.training.",
}


def is_legacy(checkpoint: dict[str, Any]) -> bool:
    """Whether ``checkpoint`` (a loaded dict) predates :class:`~pedpnp.models.pnp.PnPNet`."""
    if not checkpoint.get(HPARAMS_KEY):
        return True
    return any(k.split(".", 1)[0] in LEGACY_ROOTS for k in checkpoint["state_dict"])


def modern_targets(node: Any) -> Any:
    """``node`` (plain containers) with every moved ``_target_`` rewritten to today's path."""
    if isinstance(node, dict):
        out = {k: modern_targets(v) for k, v in node.items()}
        target = out.get("_target_")
        if isinstance(target, str):
            for old, new in MOVED_TARGETS.items():
                if target.startswith(old):
                    out["_target_"] = new + target[len(old) :]
        return out
    if isinstance(node, list):
        return [modern_targets(v) for v in node]
    return node


def _in_channels(state: dict[str, Any], prefix: str) -> int:
    """Input channels of the first convolution under ``prefix`` in a state dict."""
    for key, value in state.items():
        if key.startswith(prefix) and key.endswith("weight") and value.ndim == 4:
            return int(value.shape[1])
    raise ValueError(f"legacy checkpoint: no convolution under {prefix!r}")


def legacy_hparams(checkpoint: dict[str, Any], train_cfg: DictConfig) -> dict[str, Any]:
    """The :class:`PnPModule` arguments of a legacy run: its ``config.yaml`` (with moved targets
    rewritten; ``grid`` gives the input grid and ``horizon / dt`` the steps) and, for the input
    channels, the first convolution of each backbone stream in the weights."""
    plain = OmegaConf.to_container(train_cfg, resolve=True)
    cfg = OmegaConf.create(modern_targets(plain))
    g = cfg.grid
    state = checkpoint["state_dict"]
    return module_hparams(
        cfg,
        BEVGrid(g.x_min, g.x_max, g.y_min, g.y_max, g.resolution),
        lidar_channels=_in_channels(state, "backbone.lidar."),
        map_channels=_in_channels(state, "backbone.map."),
        num_steps=round(g.horizon / g.dt),
    )


def upgrade_state(checkpoint: dict[str, Any], train_cfg: DictConfig) -> dict[str, Any]:
    """A current checkpoint dict from a legacy one and its run's config (weights unchanged)."""
    state = {
        (f"net.{k}" if k.split(".", 1)[0] in LEGACY_ROOTS else k): v
        for k, v in checkpoint["state_dict"].items()
    }
    return {
        **checkpoint,
        "state_dict": state,
        HPARAMS_KEY: legacy_hparams(checkpoint, train_cfg),
        "hparams_name": "kwargs",
    }


def upgrade_checkpoint(
    old_ckpt: str | os.PathLike[str],
    train_config_yaml: str | os.PathLike[str],
    out_path: str | os.PathLike[str],
) -> Path:
    """Write the current-format version of the legacy ``old_ckpt`` (whose run config is
    ``train_config_yaml``) to ``out_path``; returns ``out_path``."""
    checkpoint = load_checkpoint(old_ckpt)
    if not is_legacy(checkpoint):
        raise ValueError(f"upgrade_checkpoint: {old_ckpt} is already in the current format")
    new = upgrade_state(checkpoint, OmegaConf.load(train_config_yaml))
    return save_checkpoint(new, out_path)


def unreadable_reason(path: str | os.PathLike[str]) -> str | None:
    """Why ``path`` is no Lightning checkpoint to resume from (truncated, not a torch file, no
    ``state_dict`` or ``global_step``, a pickle that needs more than weights, a content hash that
    does not match), ``None`` when it loads."""
    try:
        checkpoint = load_checkpoint(path)
    except Exception as err:  # truncated, not a torch file, unsafe, corrupt
        return f"{type(err).__name__}: {' '.join(str(err).split())[:200]}"
    if not isinstance(checkpoint, dict) or not {"state_dict", "global_step"} <= checkpoint.keys():
        return "not a Lightning checkpoint (no state_dict or global_step)"
    return None


def resume_candidates(last: str | os.PathLike[str]) -> list[Path]:
    """The other checkpoints a resume can fall back to when ``last`` is unreadable: the ``*.ckpt``
    files beside it (the epoch checkpoints of ModelCheckpoint, step checkpoints), newest first;
    not ``nonfinite-step*.ckpt`` (the state before a step that gave NaN/Inf: it would again)."""
    last = Path(last)
    found = []
    for path in last.parent.glob("*.ckpt"):
        if path.name == last.name or path.name.startswith("nonfinite-") or not path.is_file():
            continue
        try:
            found.append((path.stat().st_mtime, path.name, path))
        except OSError:  # removed meanwhile
            continue
    return [p for _, _, p in sorted(found, reverse=True)]


def pick_resume_checkpoint(last: str | os.PathLike[str]) -> tuple[Path | None, str | None]:
    """``(checkpoint to resume from, why last is unreadable)``: ``(last, None)`` when it loads,
    else the newest readable :func:`resume_candidates` (``None`` when none is) and the reason."""
    last = Path(last)
    why = unreadable_reason(last)
    if why is None:
        return last, None
    for path in resume_candidates(last):
        if unreadable_reason(path) is None:
            return path, why
    return None, why
