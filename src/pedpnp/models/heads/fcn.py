"""The per-actor FCN head (ablation ``fcn`` / ``fcn_coordconv``): no interaction, scene = ``P_agg``."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from pedpnp.geometry import BEVGrid, aggregate_occupancy, rotated_roi_align
from pedpnp.models.backbone import conv_gn_relu
from pedpnp.models.heads.categorical import CategoricalMotion


@dataclass
class HeadOutput:
    """What every prediction head returns: ``motion`` (with ``pmf``/``nll``) and ``scene``
    occupancy probabilities ``(B, T, H_s, W_s)``."""

    motion: CategoricalMotion
    scene: Tensor


def coord_channels(actor_grid: BEVGrid, n: int, device: torch.device) -> Tensor:
    """CoordConv channels ``(n, 2, h_I, w_I)``: actor-frame x and y of each cell, scaled to [-1, 1]."""
    xy = actor_grid.cell_centres(device)  # (h, w, 2)
    half = torch.tensor(
        [(actor_grid.x_max - actor_grid.x_min) / 2, (actor_grid.y_max - actor_grid.y_min) / 2],
        device=device,
    )
    centre = torch.tensor(
        [(actor_grid.x_max + actor_grid.x_min) / 2, (actor_grid.y_max + actor_grid.y_min) / 2],
        device=device,
    )
    return ((xy - centre) / half).permute(2, 0, 1)[None].expand(n, -1, -1, -1)


class FCNHead(nn.Module):
    """Rotated RoI features of ``C`` -> a small FCN -> ``T`` logit maps over the actor grid.

    ``width`` channels after a 1x1 reduction, ``layers`` 3x3 conv-GN-ReLU layers, a 1x1 output conv.
    With ``coordconv`` the actor-frame coordinates are concatenated to the RoI features.
    """

    def __init__(
        self,
        in_channels: int,
        scene_grid: BEVGrid,
        actor_grid: BEVGrid,
        num_steps: int,
        width: int = 64,
        layers: int = 3,
        coordconv: bool = False,
    ) -> None:
        super().__init__()
        self.scene_grid, self.actor_grid, self.num_steps = scene_grid, actor_grid, num_steps
        self.coordconv = coordconv
        c_in = in_channels + (2 if coordconv else 0)
        body = [conv_gn_relu(c_in, width, kernel=1)]
        body += [conv_gn_relu(width, width) for _ in range(layers)]
        self.body = nn.Sequential(*body, nn.Conv2d(width, num_steps, 1))

    def roi_features(self, context: Tensor, poses: Tensor, batch_idx: Tensor) -> Tensor:
        """``(N, C [+2], h_I, w_I)`` actor-frame features of each box."""
        feats = rotated_roi_align(context, self.scene_grid, poses, batch_idx, self.actor_grid)
        if self.coordconv:
            coords = coord_channels(self.actor_grid, feats.shape[0], feats.device)
            feats = torch.cat([feats, coords.to(feats)], 1)
        return feats

    def forward(self, context: Tensor, boxes: Tensor, batch_idx: Tensor) -> HeadOutput:
        """``context (B, C, H_s, W_s)``, ``boxes (N, 5)``, ``batch_idx (N,)`` -> :class:`HeadOutput`."""
        poses = boxes[:, :3]
        feats = self.roi_features(context, poses, batch_idx)
        if feats.shape[0] == 0:  # GroupNorm refuses empty batches; an empty frame has no actors
            logits = feats.new_zeros(0, self.num_steps, *self.actor_grid.shape)
        else:
            logits = self.body(feats)
        motion = CategoricalMotion(logits, self.actor_grid)
        scene = aggregate_occupancy(
            motion.pmf(), self.actor_grid, poses, batch_idx, self.scene_grid, context.shape[0]
        )
        return HeadOutput(motion=motion, scene=scene)
