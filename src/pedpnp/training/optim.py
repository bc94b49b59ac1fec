"""The optimiser and the learning-rate schedule (``conf/optim/``, ``conf/scheduler/``).

The paper trains with Adam at a fixed rate: ``optim=adam scheduler=none``, the defaults. The
others are for the platform's users: ``optim=adamw`` (decoupled weight decay), ``scheduler=cosine``
(per-step cosine decay to ``min_lr_ratio * lr`` at the run's last step) and ``scheduler=onecycle``
(torch's ``OneCycleLR``: warm up to ``lr`` over ``pct_start`` of the steps, then anneal). A
schedule steps once per optimiser step, over the run's ``estimated_stepping_batches``.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import torch
from torch.optim import Optimizer
from torch.optim.lr_scheduler import CosineAnnealingLR, LRScheduler, OneCycleLR

#: ``optim.name`` -> the torch optimiser class
OPTIMIZERS: dict[str, type[Optimizer]] = {"adam": torch.optim.Adam, "adamw": torch.optim.AdamW}
#: ``scheduler.name`` values
SCHEDULERS = ("none", "cosine", "onecycle")


def make_optimizer(
    params: Iterable[Any],
    name: str = "adam",
    lr: float = 1e-3,
    weight_decay: float = 0.0,
    betas: tuple[float, float] = (0.9, 0.999),
) -> Optimizer:
    """The optimiser ``name`` over ``params``."""
    if name not in OPTIMIZERS:
        raise ValueError(f"optim.name = {name!r}: allowed: {', '.join(OPTIMIZERS)}")
    return OPTIMIZERS[name](params, lr=lr, weight_decay=weight_decay, betas=tuple(betas))


def make_scheduler(
    optimizer: Optimizer, spec: dict[str, Any] | None, total_steps: int
) -> LRScheduler | None:
    """The schedule ``spec`` (``{"name": ..., its keys}``; ``None`` or ``none``: no schedule) over
    ``total_steps`` optimiser steps, from the optimiser's learning rate."""
    name = (spec or {}).get("name", "none")
    if name == "none":
        return None
    if total_steps < 1:
        raise ValueError(f"scheduler={name}: needs the run's step count, got {total_steps}")
    lr = optimizer.param_groups[0]["lr"]
    if name == "cosine":
        eta_min = float(spec.get("min_lr_ratio", 0.0)) * lr  # type: ignore[union-attr]
        return CosineAnnealingLR(optimizer, T_max=total_steps, eta_min=eta_min)
    if name == "onecycle":
        pct = float(spec.get("pct_start", 0.3))  # type: ignore[union-attr]
        return OneCycleLR(optimizer, max_lr=lr, total_steps=total_steps, pct_start=pct)
    raise ValueError(f"scheduler.name = {name!r}: allowed: {', '.join(SCHEDULERS)}")
