"""Social-STGCNN baseline (Mohamed, Qian, Elhoseiny, Claudel, "Social-STGCNN: A Social
Spatio-Temporal Graph Convolutional Neural Network for Human Trajectory Prediction", CVPR 2020),
adapted to this platform.

Kept from the paper: a graph over the frame's pedestrians with the kernel adjacency
``a_ij = 1 / ||p_i - p_j||`` (0 on the diagonal and for coincident actors), normalised as
``Lambda^-1/2 (A + I) Lambda^-1/2``; ST-GCN layers (graph convolution, then a temporal convolution of
kernel ``temporal_kernel``, PReLU, residual); a TXP-CNN (convolutions that treat the time axis as
channels, PReLU, residual) giving a bivariate Gaussian per future step; trained by its NLL.

Adapted: Social-STGCNN's graph signal is the observed relative trajectory over T_obs steps and the
TXP-CNN maps T_obs to T_pred; here each actor's vector from
:class:`~pedpnp.models.heads.baselines.common.ActorEncoder` is projected to a sequence of
``emb_channels`` features over the T future steps, so the ST-GCN's temporal convolutions run over
the future steps and the TXP-CNN maps T to T (over the feature axis). The adjacency uses the
actors' positions at t0 for every step (the original recomputes it per observed step). ``rounds``
ST-GCN layers, ``txp_layers`` TXP-CNN layers. Means are cumulative sums of per-step displacements.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from pedpnp.models.heads.baselines.common import BaselineHead, gaussian_params
from pedpnp.models.motion.mixture import MixtureMotion


def kernel_adjacency(xy: Tensor, batch_idx: Tensor, eps: float = 1e-3) -> Tensor:
    """Normalised inverse-distance adjacency ``(N, N)`` over actors of the same frame."""
    n = xy.shape[0]
    d = torch.cdist(xy.float(), xy.float())
    same = batch_idx[:, None] == batch_idx[None, :]
    a = torch.where(same & (d > eps), 1.0 / d.clamp_min(eps), torch.zeros_like(d))
    a = a + torch.eye(n, device=xy.device, dtype=a.dtype)
    deg = a.sum(1).rsqrt()
    return (deg[:, None] * a * deg[None, :]).to(xy.dtype)


class STGCNLayer(nn.Module):
    """Graph conv over actors, temporal conv over steps, PReLU, residual: ``(N, C, T)``."""

    def __init__(self, channels: int, temporal_kernel: int = 3) -> None:
        super().__init__()
        self.graph = nn.Conv1d(channels, channels, 1)
        self.temporal = nn.Conv1d(channels, channels, temporal_kernel, 1, temporal_kernel // 2)
        self.act = nn.PReLU()

    def forward(self, x: Tensor, adj: Tensor) -> Tensor:
        y = torch.einsum("ij,jct->ict", adj, self.graph(x))
        return self.act(self.temporal(y) + x)


class SocialSTGCNNHead(BaselineHead):
    """Social-STGCNN: ST-GCN over the actor graph, TXP-CNN over steps -> one Gaussian per step."""

    def __init__(self, *args, txp_layers: int = 3, temporal_kernel: int = 3, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        e, t = self.emb_channels, self.num_steps
        self.embed = nn.Linear(self.message_channels, e * t)
        self.st_gcn = nn.ModuleList(STGCNLayer(e, temporal_kernel) for _ in range(self.rounds))
        self.txp = nn.ModuleList(nn.Conv1d(t, t, 3, 1, 1) for _ in range(txp_layers))
        self.txp_act = nn.ModuleList(nn.PReLU() for _ in range(txp_layers))
        self.output = nn.Linear(e, 5)

    def predict(self, fmap: Tensor, vec: Tensor, poses: Tensor, batch_idx: Tensor) -> MixtureMotion:
        n, e, t = vec.shape[0], self.emb_channels, self.num_steps
        x = self.embed(vec).reshape(n, e, t)
        adj = kernel_adjacency(poses[:, :2], batch_idx)
        for layer in self.st_gcn:
            x = layer(x, adj)
        v = x.transpose(1, 2)  # (N, T, C): time as channels
        for conv, act in zip(self.txp, self.txp_act, strict=True):
            v = act(conv(v)) + v
        raw = self.output(v)[:, None]  # (N, 1, T, 5)
        std, rho = gaussian_params(raw[..., 2:], self.min_std)
        return MixtureMotion(
            logits=vec.new_zeros(n, 1),
            mean=raw[..., :2].cumsum(2),
            std=std,
            rho=rho,
            actor_grid=self.actor_grid,
            subsample=self.subsample,
        )
