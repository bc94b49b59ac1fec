"""Factories shared by the tests: a tiny PnP module and a hand-made batch it can overfit."""

from __future__ import annotations

import torch

from pedpnp.core.geometry import BEVGrid, rasterize_discs
from pedpnp.data.types import Batch
from pedpnp.models.backbone import TwoStreamBackbone
from pedpnp.models.heads.sagnn import SAGNNHead
from pedpnp.training.curriculum import Curriculum
from pedpnp.training.losses import LossWeights
from pedpnp.training.module import PnPModule

INPUT = BEVGrid(-6.4, 6.4, -6.4, 6.4, 0.4)  # 32 x 32 -> scene 8 x 8 at 1.6 m
ACTOR = BEVGrid.centred(8, 8, 0.5)
T = 2


def make_module(curriculum: Curriculum | None = None) -> PnPModule:
    def backbone(**kw):
        return TwoStreamBackbone(
            lidar_widths=(8, 8, 16, 16),
            lidar_layers=(1, 1, 1, 1),
            map_widths=(4, 4, 8, 8),
            map_layers=(1, 1, 1, 1),
            header_width=16,
            header_layers=2,
            **kw,
        )

    def head(**kw):
        return SAGNNHead(
            state_channels=8,
            actor_layers=1,
            actor_actor=False,
            actor_scene=False,
            scene_actor=False,
            coordconv=False,
            **kw,
        )

    return PnPModule(
        backbone=backbone,
        head=head,
        input_grid=INPUT,
        actor_grid=ACTOR,
        lidar_channels=3,
        map_channels=2,
        num_steps=T,
        detection={"pos_radius": 1.0, "header_width": 16, "score_threshold": 0.05},
        loss=LossWeights(),
        curriculum=curriculum or Curriculum(warmup_steps=0, drop=0.0, floor=1.0),
    )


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
