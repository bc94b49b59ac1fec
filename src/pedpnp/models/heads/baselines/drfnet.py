"""DRF-Net baseline (Jain, Casas, Liao, Xiong, Feng, Segal, Urtasun, "Discrete Residual Flow for
Probabilistic Pedestrian Behavior Prediction", CoRL 2019), adapted to this platform.

Kept from the paper: the future is a categorical distribution over a spatial grid per step, rolled
out autoregressively by discrete residual flow: starting from an initial categorical concentrated at
the actor's current position, each step adds a residual in log space,
``log p_t = log_softmax(log p_{t-1} + r_t)``, where ``r_t`` comes from a CNN conditioned on the
actor's features and on the previous step's distribution ``p_{t-1}``; trained by the categorical
NLL of each step.

Adapted: DRF-Net rasterises the scene and the actor's past into a shared feature map; here the
conditioning is the per-actor map and vector of
:class:`~pedpnp.models.heads.baselines.common.ActorEncoder` (RoI features of C on the actor grid; the
vector, projected to ``emb_channels``, is tiled over the grid). The grid is the actor grid (the
paper's is scene-sized around the actor). One residual CNN (``flow_layers`` 3x3 conv-GN-ReLU layers
of ``scene_channels``, then a 3x3 conv) is shared by all steps, told the step by a constant
``t / T`` channel. The initial distribution is a Gaussian bump of ``init_std`` metres at the origin
in log space, floored at ``init_floor`` so every cell stays reachable.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from pedpnp.models.heads.baselines.common import BaselineHead
from pedpnp.models.layers import conv_gn_relu
from pedpnp.models.motion.categorical import GridMotion


class DRFNetHead(BaselineHead):
    """DRF-Net: an initial categorical and per-step CNN residuals in log space."""

    def __init__(
        self,
        *args,
        flow_layers: int = 2,
        init_std: float = 0.5,
        init_floor: float = -10.0,
        **kwargs,
    ) -> None:
        super().__init__(*args, **kwargs)
        d_s, e, w = self.encoder.state_channels, self.emb_channels, self.scene_channels
        self.init_std, self.init_floor = init_std, init_floor
        self.tile = nn.Linear(self.message_channels, e)
        c_in = d_s + e + 2  # features, tiled vector, p_{t-1}, step channel
        layers = [conv_gn_relu(c_in if i == 0 else w, w) for i in range(flow_layers)]
        self.flow = nn.Sequential(*layers, nn.Conv2d(w if flow_layers else c_in, 1, 3, 1, 1))
        nn.init.normal_(self.flow[-1].weight, std=1e-2)  # start close to the identity flow
        nn.init.zeros_(self.flow[-1].bias)

    def initial_log_pmf(self, n: int, device: torch.device) -> Tensor:
        """``(n, h, w)`` log of the initial categorical (see the module docstring)."""
        centres = self.actor_grid.cell_centres(device)
        log_p = (-0.5 * (centres**2).sum(-1) / self.init_std**2).clamp_min(self.init_floor)
        log_p = torch.log_softmax(log_p.flatten(), 0).reshape(centres.shape[:2])
        return log_p[None].expand(n, -1, -1)

    def predict(self, fmap: Tensor, vec: Tensor, poses: Tensor, batch_idx: Tensor) -> GridMotion:
        n, (h, w), t_max = fmap.shape[0], self.actor_grid.shape, self.num_steps
        if n == 0:
            return GridMotion(fmap.new_zeros(0, t_max, h, w), self.actor_grid)
        cond = torch.cat([fmap, self.tile(vec)[:, :, None, None].expand(-1, -1, h, w)], 1)
        log_p = self.initial_log_pmf(n, fmap.device).to(fmap)
        steps = []
        for t in range(t_max):
            step = fmap.new_full((n, 1, h, w), (t + 1) / t_max)
            r = self.flow(torch.cat([cond, log_p.exp()[:, None], step], 1))[:, 0]
            log_p = torch.log_softmax((log_p + r).flatten(1), 1).reshape(n, h, w)
            steps.append(log_p)
        return GridMotion(torch.stack(steps, 1), self.actor_grid)
