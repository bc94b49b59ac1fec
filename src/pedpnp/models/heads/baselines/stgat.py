"""STGAT baseline (Huang, Bi, Li, Ma, Wang, "STGAT: Modeling Spatial-Temporal Interactions for
Human Trajectory Prediction", ICCV 2019), adapted to this platform.

Kept from the paper: multi-head graph attention (GAT) layers over the frame's pedestrians; an LSTM
decoder whose initial state concatenates the actor's own feature, its attention output and a
Gaussian noise vector ``z`` (``noise_dim``), rolling out per-step displacements fed back through a
linear embedding; a generative model trained with the variety loss (squared error of the best of
``train_samples`` = 20 samples), and ``eval_samples`` = 50 samples per actor at evaluation, turned
into a pmf by a per-step KDE (``bandwidth``, ``kde_min_std``; see
:mod:`pedpnp.models.motion.discretize`).

Adapted: STGAT's per-pedestrian state comes from an LSTM over the observed trajectory (M-LSTM) and
its temporal G-LSTM; here it is the vector of
:class:`~pedpnp.models.heads.baselines.common.ActorEncoder`, attended over directly (there is no observed
sequence). Attention runs over the platform's k-nearest / radius graph plus self-loops (STGAT:
everyone in the scene). ``rounds`` GAT layers of ``heads`` heads, ``emb_channels`` per head, with
residual connections; the first decoder input embeds a zero displacement.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from pedpnp.models.heads.baselines.common import BaselineHead
from pedpnp.models.layers import knn_radius_graph, mlp
from pedpnp.models.motion.samples import SampleMotion


class GATLayer(nn.Module):
    """Multi-head graph attention with a residual: ``h (N, D)`` over edges ``src -> dst``."""

    def __init__(self, channels: int, heads: int, head_channels: int) -> None:
        super().__init__()
        self.heads, self.head_channels = heads, head_channels
        self.proj = nn.Linear(channels, heads * head_channels, bias=False)
        self.att_src = nn.Parameter(torch.randn(heads, head_channels) * 0.1)
        self.att_dst = nn.Parameter(torch.randn(heads, head_channels) * 0.1)
        self.out = nn.Linear(heads * head_channels, channels)

    def forward(self, h: Tensor, src: Tensor, dst: Tensor) -> Tensor:
        """``h (N, D)``, edges ``(E,)`` (including self-loops) -> ``(N, D)``."""
        n, k = h.shape[0], self.heads
        z = self.proj(h).reshape(n, k, self.head_channels)
        score = F.leaky_relu(
            (z[src] * self.att_src).sum(-1) + (z[dst] * self.att_dst).sum(-1), 0.2
        )  # (E, heads)
        top = score.new_full((n, k), -torch.inf).scatter_reduce(
            0, dst[:, None].expand(-1, k), score, "amax", include_self=True
        )
        ex = torch.exp(score - top[dst])
        alpha = ex / ex.new_zeros(n, k).index_add(0, dst, ex)[dst]
        msg = alpha[..., None] * z[src]  # (E, heads, C); under autocast alpha may be wider than z
        agg = msg.new_zeros(z.shape).index_add(0, dst, msg)
        return h + self.out(F.elu(agg.reshape(n, self.heads * self.head_channels)))


class STGATHead(BaselineHead):
    """STGAT: GAT over actors, noise-driven LSTM decoder -> trajectory samples."""

    def __init__(
        self,
        *args,
        heads: int = 4,
        noise_dim: int = 16,
        train_samples: int = 20,
        eval_samples: int = 50,
        bandwidth: str | float = "scott",
        kde_min_std: float = 0.05,
        neighbours: int = 6,
        radius: float = 32.0,
        **kwargs,
    ) -> None:
        super().__init__(*args, **kwargs)
        d, e = self.message_channels, self.emb_channels
        self.neighbours, self.radius, self.noise_dim = neighbours, radius, noise_dim
        self.train_samples, self.eval_samples = train_samples, eval_samples
        self.bandwidth, self.kde_min_std = bandwidth, kde_min_std
        self.gat = nn.ModuleList(GATLayer(d, heads, e) for _ in range(self.rounds))
        self.init_state = mlp(2 * d + noise_dim, d, d)
        self.disp_emb = nn.Linear(2, e)
        self.lstm = nn.LSTMCell(e, d)
        self.disp = nn.Linear(d, 2)

    def predict(self, fmap: Tensor, vec: Tensor, poses: Tensor, batch_idx: Tensor) -> SampleMotion:
        n = vec.shape[0]
        k = self.train_samples if self.training else self.eval_samples
        src, dst = knn_radius_graph(poses[:, :2], batch_idx, self.neighbours, self.radius)
        loops = torch.arange(n, device=vec.device)
        src, dst = torch.cat([src, loops]), torch.cat([dst, loops])
        g = vec
        for layer in self.gat:
            g = layer(g, src, dst)
        z = torch.randn(n, k, self.noise_dim, device=vec.device, dtype=vec.dtype)
        ctx = torch.cat([vec, g], 1)[:, None].expand(-1, k, -1)
        h = self.init_state(torch.cat([ctx, z], -1).flatten(0, 1))
        c = torch.zeros_like(h)
        delta = h.new_zeros(n * k, 2)
        pos, out = h.new_zeros(n * k, 2), []
        for _ in range(self.num_steps):
            h, c = self.lstm(self.disp_emb(delta), (h, c))
            delta = self.disp(h)
            pos = pos + delta
            out.append(pos)
        samples = torch.stack(out, 1).reshape(n, k, self.num_steps, 2)
        return SampleMotion(
            samples=samples,
            actor_grid=self.actor_grid,
            subsample=self.subsample,
            bandwidth=self.bandwidth,
            min_std=self.kde_min_std,
        )
