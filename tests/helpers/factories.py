"""Factories shared by the tests: a tiny PnP module and a hand-made batch it can overfit."""

from __future__ import annotations

import dataclasses
from typing import Any

import torch

from pedpnp.core.geometry import BEVGrid, rasterize_discs
from pedpnp.data.types import Batch
from pedpnp.training.curriculum import Curriculum
from pedpnp.training.module import PnPModule

INPUT = BEVGrid(-6.4, 6.4, -6.4, 6.4, 0.4)  # 32 x 32 -> scene 8 x 8 at 1.6 m
ACTOR = BEVGrid.centred(8, 8, 0.5)
T = 2
BACKBONE = "pedpnp.models.backbone.TwoStreamBackbone"
SAGNN = "pedpnp.models.heads.sagnn.SAGNNHead"


def module_kwargs(
    curriculum: Curriculum | dict[str, Any] | None = None,
    *,
    width: int = 8,
    header_layers: int = 2,
    messages: bool = False,
    head: dict[str, Any] | None = None,
    detection: dict[str, Any] | None = None,
    metrics: dict[str, Any] | None = None,
    nan_policy: str = "stop",
    input_grid: BEVGrid = INPUT,
    lidar_channels: int = 3,
    map_channels: int = 2,
    num_steps: int = T,
    seed: int = 0,
) -> dict[str, Any]:
    """The plain :class:`PnPModule` arguments of a tiny SA-GNN model.

    ``width``: LiDAR stream widths ``(w, w, 2w, 2w)``, map ``(w/2, w/2, w, w)``, backbone and
    detection headers ``2w``, SA-GNN state ``w``. ``messages``: SA-GNN's actor-actor, actor-scene
    and scene-actor messages (off: the head is an actor-only CNN). ``head``, ``detection`` and
    ``metrics`` override single keys. ``curriculum`` default: ground truth only.
    """
    if curriculum is None:
        curriculum = Curriculum(warmup_steps=0, drop=0.0, floor=1.0)
    if isinstance(curriculum, Curriculum):
        curriculum = dataclasses.asdict(curriculum)
    half = max(width // 2, 1)
    return {
        "backbone": {
            "_target_": BACKBONE,
            "lidar_widths": [width, width, 2 * width, 2 * width],
            "lidar_layers": [1, 1, 1, 1],
            "map_widths": [half, half, width, width],
            "map_layers": [1, 1, 1, 1],
            "header_width": 2 * width,
            "header_layers": header_layers,
        },
        "model": {
            "_target_": SAGNN,
            "state_channels": width,
            "actor_layers": 1,
            "coordconv": False,
            "actor_actor": messages,
            "actor_scene": messages,
            "scene_actor": messages,
            **(head or {}),
        },
        "input_grid": dataclasses.asdict(input_grid),
        "actor_grid": dataclasses.asdict(ACTOR),
        "lidar_channels": lidar_channels,
        "map_channels": map_channels,
        "num_steps": num_steps,
        "detection": {
            "pos_radius": 1.0,
            "header_width": 2 * width,
            "score_threshold": 0.05,
            **(detection or {}),
        },
        "loss": {"weights": {}, "hard_negative_ratio": 3.0, "reduction": "mean"},
        "curriculum": dict(curriculum),
        "metrics": metrics,
        "nan_policy": nan_policy,
        "seed": seed,
    }


def make_module(curriculum: Curriculum | dict[str, Any] | None = None, **kwargs: Any) -> PnPModule:
    """A tiny :class:`PnPModule` (see :func:`module_kwargs` for the switches)."""
    return PnPModule(**module_kwargs(curriculum, **kwargs))


def make_batch(seed: int = 0, actors_per_frame: tuple[int, ...] = (3, 2)) -> Batch:
    g = torch.Generator().manual_seed(seed)
    b = len(actors_per_frame)
    n = sum(actors_per_frame)
    boxes = torch.zeros(n, 5)
    boxes[:, :2] = torch.rand(n, 2, generator=g) * 8 - 4
    boxes[:, 2] = torch.rand(n, generator=g) * 6 - 3
    boxes[:, 3:] = 0.6
    vel = torch.stack([torch.cos(boxes[:, 2]), torch.sin(boxes[:, 2])], -1)
    steps = torch.arange(1, T + 1).float()[None, :, None]
    future = boxes[:, None, :2] + 0.5 * steps * vel[:, None]
    batch_idx = torch.repeat_interleave(torch.arange(b), torch.tensor(actors_per_frame))
    lidar = torch.zeros(b, 3, *INPUT.shape)
    rc = INPUT.pixel_index(boxes[:, :2])
    lidar[batch_idx, 0, rc[:, 0], rc[:, 1]] = 1.0  # a pedestrian shows as occupied voxels
    occ = torch.zeros(b, T, 8, 8)
    for f in range(b):
        sel = batch_idx == f
        grid = INPUT.scaled(4)
        occ[f] = torch.from_numpy(
            rasterize_discs(
                future[sel].numpy(), torch.ones(int(sel.sum()), T).bool().numpy(), grid, 0.3
            )
        )
    return Batch(
        lidar=lidar,
        map=torch.rand(b, 2, *INPUT.shape, generator=g).round(),
        gt_boxes=boxes,
        gt_future=future,
        gt_future_valid=torch.ones(n, T, dtype=torch.bool),
        gt_num_points=torch.full((n,), 10),
        batch_idx=batch_idx,
        occupancy=occ,
        meta=[{} for _ in range(b)],
    )
