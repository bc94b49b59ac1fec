"""SpAGNN baseline (Casas, Gulino, Liao, Urtasun, "SpAGNN: Spatially-Aware Graph Neural Networks for
Relational Behavior Forecasting from Sensor Data", ICRA 2020), adapted to this platform.

Kept from the paper: vector node states initialised from per-actor sensor features (SpAGNN is itself
a joint perception-and-prediction model, so this is its own setting); messages carry the sender's
state and its pose relative to the receiver expressed in the receiver's frame (the "spatially
aware" part); GRU node updates over ``rounds`` rounds of message passing on the actor graph; output a
bivariate Gaussian ``(mu, sigma_x, sigma_y, rho)`` per future step in the actor frame, trained by its
NLL.

Adapted: the node initialisation is :class:`~pedpnp.models.heads.baselines.common.ActorEncoder` (shared
by every baseline) instead of SpAGNN's own RoI feature CNN; the graph is the platform's k-nearest /
radius graph (:func:`~pedpnp.models.layers.knn_radius_graph`) rather than SpAGNN's fully connected one
(the same graph SA-GNN uses); messages ``m_ji = MLP(h_i, h_j, E(pose_j in frame i))`` with a learned
pose embedding ``E`` of ``emb_channels``, aggregated by max over neighbours (as in SA-GNN); the paper
also re-projects the sender's current output into the receiver's frame, which is left out. Means are
cumulative sums of per-step displacements.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from pedpnp.models.heads.baselines.common import BaselineHead, gaussian_params, relative_pose
from pedpnp.models.layers import knn_radius_graph, mlp
from pedpnp.models.motion.mixture import MixtureMotion


class SpAGNNHead(BaselineHead):
    """SpAGNN: vector GNN with pose-aware messages and GRU updates -> one Gaussian per step."""

    def __init__(self, *args, neighbours: int = 6, radius: float = 32.0, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        d, e = self.message_channels, self.emb_channels
        self.neighbours, self.radius = neighbours, radius
        self.pose_emb = mlp(4, e, e)
        self.message = mlp(2 * d + e, d, d)
        self.update = nn.GRUCell(d, d)
        self.output = mlp(d, d, self.num_steps * 5)

    def predict(self, fmap: Tensor, vec: Tensor, poses: Tensor, batch_idx: Tensor) -> MixtureMotion:
        h = vec
        src, dst = knn_radius_graph(poses[:, :2], batch_idx, self.neighbours, self.radius)
        if src.numel():
            rel = self.pose_emb(relative_pose(poses[src], poses[dst]))
        for _ in range(self.rounds):
            agg = h.new_zeros(h.shape)
            if src.numel():
                msg = self.message(torch.cat([h[dst], h[src], rel], 1))
                agg = agg.scatter_reduce(
                    0, dst[:, None].expand_as(msg), msg, "amax", include_self=False
                )
            h = self.update(agg, h)
        raw = self.output(h).reshape(-1, 1, self.num_steps, 5)
        std, rho = gaussian_params(raw[..., 2:], self.min_std)
        return MixtureMotion(
            logits=h.new_zeros(h.shape[0], 1),
            mean=raw[..., :2].cumsum(2),
            std=std,
            rho=rho,
            actor_grid=self.actor_grid,
            subsample=self.subsample,
        )
