"""MultiPath baseline (Chai, Sapp, Bansal, Anguelov, "MultiPath: Multiple Probabilistic Anchor
Trajectory Hypotheses for Behavior Prediction", CoRL 2019), adapted to this platform.

Kept from the paper: a fixed set of K anchor trajectories from k-means over training futures in the
agent-centric (actor) frame; from one per-actor feature, a softmax over anchors and, per anchor and
step, a Gaussian offset ``(mu - anchor, sigma_x, sigma_y, rho)``; the forecast at step t is the mixture
``sum_k pi_k N(a_kt + mu_kt, Sigma_kt)``; loss = cross-entropy on the anchor closest (summed squared
distance over steps) to the ground truth + NLL of that anchor's Gaussians.

Adapted: the per-actor feature is :class:`~pedpnp.models.heads.baselines.common.ActorEncoder` (the paper
crops a rasterised-history CNN feature around the agent; here the crop is of C), followed by an
MLP. The CE of each actor is spread evenly over its applying steps so the module's per-step mean
keeps the paper's per-actor sum ``CE + sum_t NLL_t`` up to the step count.

Anchors (:class:`AnchorBank`): the head cannot read the data split, so the bank fits itself from the
futures the training loss sees: after each of the first ``anchor_batches`` training batches it
re-runs k-means (k-means++ init, fixed seed, ``kmeans_iters`` Lloyd steps) on every fully applying
trajectory seen so far whose steps all lie on the actor grid (this drops the garbage futures of
unmatched detections); then it freezes. The anchors are registered buffers, so the checkpoint is
their cache and evaluation of a trained model uses exactly the anchors it was trained with. Before
the first training batch (an untrained model) every anchor is the stationary trajectory (all
zeros). Under DDP each rank fits from its own batches.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from pedpnp.core.geometry import world_to_actor
from pedpnp.models.heads.baselines.common import BaselineHead, gaussian_params
from pedpnp.models.layers import mlp
from pedpnp.models.motion.categorical import steps_mask
from pedpnp.models.motion.mixture import MixtureMotion


def kmeans(points: Tensor, k: int, iters: int = 50, seed: int = 0) -> Tensor:
    """Lloyd's k-means with k-means++ initialisation: ``points (M, D)`` -> centres ``(k, D)``.

    Deterministic for a given ``seed``; with ``M < k`` some centres repeat.
    """
    m = points.shape[0]
    if m == 0:
        return points.new_zeros(k, points.shape[1])
    g = torch.Generator().manual_seed(seed)
    pts = points.detach().float().cpu()
    centres = [pts[torch.randint(m, (1,), generator=g)]]
    d2 = ((pts - centres[0]) ** 2).sum(1)
    for _ in range(1, k):
        if d2.sum() <= 0:
            idx = torch.randint(m, (1,), generator=g)
        else:
            idx = torch.multinomial(d2, 1, generator=g)
        centres.append(pts[idx])
        d2 = torch.minimum(d2, ((pts - pts[idx]) ** 2).sum(1))
    c = torch.cat(centres)
    for _ in range(iters):
        assign = torch.cdist(pts, c).argmin(1)
        sums = torch.zeros_like(c).index_add_(0, assign, pts)
        counts = torch.bincount(assign, minlength=k).float()
        c = torch.where(counts[:, None] > 0, sums / counts.clamp_min(1)[:, None], c)
    return c.to(points)


class AnchorBank(nn.Module):
    """K anchor trajectories ``(K, T, 2)`` fitted from the first training batches (see module doc)."""

    def __init__(
        self,
        num_anchors: int,
        num_steps: int,
        anchor_batches: int = 16,
        kmeans_iters: int = 50,
        max_trajectories: int = 50_000,
        seed: int = 0,
    ) -> None:
        super().__init__()
        self.num_anchors, self.num_steps = num_anchors, num_steps
        self.anchor_batches, self.kmeans_iters = anchor_batches, kmeans_iters
        self.max_trajectories, self.seed = max_trajectories, seed
        self.register_buffer("anchors", torch.zeros(num_anchors, num_steps, 2))
        self.register_buffer("batches_seen", torch.zeros((), dtype=torch.long))
        self._seen: list[Tensor] = []

    @property
    def frozen(self) -> bool:
        return int(self.batches_seen) >= self.anchor_batches

    @torch.no_grad()
    def observe(self, targets: Tensor, keep: Tensor) -> None:
        """Add actor-frame futures ``targets (N, T, 2)`` where ``keep (N,)``; refit k-means."""
        if self.frozen:
            return
        self._seen.append(targets[keep].detach().reshape(-1, self.num_steps * 2).cpu())
        pts = torch.cat(self._seen)[: self.max_trajectories]
        self._seen = [pts]
        self.batches_seen += 1
        if pts.shape[0]:
            centres = kmeans(pts, self.num_anchors, self.kmeans_iters, self.seed)
            self.anchors.copy_(centres.reshape(self.anchors.shape).to(self.anchors))
        if self.frozen:
            self._seen = []


@dataclass(eq=False)
class AnchorMixtureMotion(MixtureMotion):
    """:class:`MixtureMotion` around anchors ``(K, T, 2)``, trained by MultiPath's loss."""

    anchors: Tensor | None = None
    bank: AnchorBank | None = None

    def loss_world(
        self, future: Tensor, poses: Tensor, valid: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        """``CE(closest anchor) / #steps + NLL_t(closest anchor)`` per step; ``(N, T)`` twice."""
        applies = steps_mask(future, valid)
        y = torch.nan_to_num(world_to_actor(poses, torch.nan_to_num(future)))
        if self.bank is not None:
            on_grid = self.actor_grid.contains(y).all(1)
            self.bank.observe(y, applies.all(1) & on_grid)
        d2 = ((self.anchors[None] - y[:, None]) ** 2).sum(-1)  # (N, K, T)
        closest = (d2 * applies[:, None]).sum(-1).argmin(1)  # (N,)
        ce = nn.functional.cross_entropy(self.logits, closest, reduction="none")  # (N,)
        rows = torch.arange(y.shape[0], device=y.device)
        nll = self.component_nll(y)[rows, closest]  # (N, T)
        steps = applies.sum(1, keepdim=True).clamp_min(1)
        loss = nll + ce[:, None] / steps
        return torch.where(applies, loss, torch.zeros_like(loss)), applies


class MultiPathHead(BaselineHead):
    """MultiPath: anchor classification + per-anchor, per-step Gaussian offsets (a GMM per step)."""

    def __init__(
        self,
        *args,
        num_anchors: int = 16,
        anchor_batches: int = 16,
        kmeans_iters: int = 50,
        **kwargs,
    ) -> None:
        super().__init__(*args, **kwargs)
        d, k, t = self.message_channels, num_anchors, self.num_steps
        self.num_anchors = k
        self.bank = AnchorBank(k, t, anchor_batches, kmeans_iters)
        self.output = mlp(d, d, k + k * t * 5)

    def predict(
        self, fmap: Tensor, vec: Tensor, poses: Tensor, batch_idx: Tensor
    ) -> AnchorMixtureMotion:
        k, t = self.num_anchors, self.num_steps
        raw = self.output(vec)
        logits, params = raw[:, :k], raw[:, k:].reshape(-1, k, t, 5)
        std, rho = gaussian_params(params[..., 2:], self.min_std)
        anchors = self.bank.anchors.clone()  # the set these offsets are relative to
        return AnchorMixtureMotion(
            logits=logits,
            mean=anchors + params[..., :2],
            std=std,
            rho=rho,
            actor_grid=self.actor_grid,
            subsample=self.subsample,
            anchors=anchors,
            bank=self.bank if self.training else None,
        )
