"""What the five baselines share: the per-actor context from C, the size vocabulary, P_agg.

The paper's adaptation (appendix, "Baselines"): the per-actor context those methods build from past
trajectories is replaced by features from the shared backbone. :class:`ActorEncoder` is that
extractor, the same for all five heads: rotated RoIAlign of ``C`` on each actor's grid (the same
RoI features as SA-GNN), CoordConv channels, a 1x1 conv-GN-ReLU to ``state_channels``,
``actor_layers`` 3x3 conv-GN-ReLU layers, then F_actor's strided reduction
(:class:`~pedpnp.models.layers.VectorEncoder`) to a ``message_channels`` vector.

:class:`BaselineHead` takes the size keys the scale files set on ``model.*`` (so one
``scale=smoke|cpu|paper`` sizes every head alike); each key means:

==================  ==========================================================================
``state_channels``  width of the per-actor RoI CNN (all heads)
``actor_layers``    its 3x3 layers (all heads)
``message_channels`` the per-actor context vector and the hidden width of every MLP/GNN/RNN
``emb_channels``    a head's small embedding: SpAGNN relative pose, STGAT displacement and
                    noise, Social-STGCNN per-step node features, DRF-Net tiled context;
                    MultiPath has none
``scene_channels``  width of map-shaped CNNs after the encoder: DRF-Net's flow CNN only
``rounds``          interaction layers: SpAGNN rounds, STGAT GAT layers, Social-STGCNN ST-GCN
                    layers; MultiPath and DRF-Net have none
==================  ==========================================================================

Outputs: every head returns a motion object with ``pmf``/``nll``/``loss_world`` and, as scene
occupancy, ``P_agg`` (:func:`~pedpnp.core.geometry.aggregate_occupancy`) of its pmf.
``scene_grad`` is ``loss.scene_grad_to_actors``, the one rule for every head (SA-GNN's included):
true lets the scene BCE train the head through ``P_agg``; false trains it on its own motion loss
only, as in the baselines' papers: ``P_agg`` is then computed without gradient during training (and
at ``train_subsample`` sub-points per cell, since it is only logged), and the scene term is logged
but trains nothing.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from pedpnp.core.geometry import BEVGrid, aggregate_occupancy, rotated_roi_align, wrap_angle
from pedpnp.models.layers import VectorEncoder, conv_gn_relu, coord_channels
from pedpnp.models.motion.categorical import HeadOutput
from pedpnp.models.motion.discretize import DEFAULT_SUBSAMPLE


class ActorEncoder(nn.Module):
    """Per-actor context: ``(C, poses, batch_idx)`` -> ``(map (N, D_s, h_I, w_I), vector (N, D'))``."""

    def __init__(
        self,
        in_channels: int,
        scene_grid: BEVGrid,
        actor_grid: BEVGrid,
        state_channels: int,
        message_channels: int,
        actor_layers: int = 2,
        coordconv: bool = True,
    ) -> None:
        super().__init__()
        if actor_grid.height != actor_grid.width:
            raise ValueError(f"ActorEncoder: the actor grid must be square, got {actor_grid.shape}")
        self.scene_grid, self.actor_grid, self.coordconv = scene_grid, actor_grid, coordconv
        self.state_channels, self.message_channels = state_channels, message_channels
        layers = [conv_gn_relu(in_channels + (2 if coordconv else 0), state_channels, kernel=1)]
        layers += [conv_gn_relu(state_channels, state_channels) for _ in range(actor_layers)]
        self.cnn = nn.Sequential(*layers)
        self.reduce = nn.Sequential(
            VectorEncoder(state_channels, message_channels, actor_grid.height), nn.ReLU()
        )

    def forward(self, context: Tensor, poses: Tensor, batch_idx: Tensor) -> tuple[Tensor, Tensor]:
        """``context (B, C, H_s, W_s)``, ``poses (N, 3)``, ``batch_idx (N,)``; N may be 0."""
        n = poses.shape[0]
        if n == 0:  # GroupNorm refuses empty batches
            h, w = self.actor_grid.shape
            return (
                context.new_zeros(0, self.state_channels, h, w),
                context.new_zeros(0, self.message_channels),
            )
        feats = rotated_roi_align(context, self.scene_grid, poses, batch_idx, self.actor_grid)
        if self.coordconv:
            coords = coord_channels(self.actor_grid, n, feats.device).to(feats)
            feats = torch.cat([feats, coords], 1)
        fmap = self.cnn(feats)
        return fmap, self.reduce(fmap)


def relative_pose(src: Tensor, dst: Tensor) -> Tensor:
    """Sender poses ``src (E, 3)`` in the frames of receivers ``dst (E, 3)``.

    Returns ``(E, 4)``: ``dx, dy`` (metres, receiver frame), ``cos, sin`` of the heading difference.
    """
    d = src[:, :2] - dst[:, :2]
    c, s = torch.cos(dst[:, 2]), torch.sin(dst[:, 2])
    local = torch.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], -1)
    dh = wrap_angle(src[:, 2] - dst[:, 2])
    return torch.cat([local, torch.cos(dh)[:, None], torch.sin(dh)[:, None]], -1)


def gaussian_params(raw: Tensor, min_std: float) -> tuple[Tensor, Tensor]:
    """Raw ``(..., 3)`` -> ``std (..., 2) = min_std + softplus``, ``rho (...) = 0.95 tanh``."""
    std = min_std + nn.functional.softplus(raw[..., :2])
    rho = 0.95 * torch.tanh(raw[..., 2])
    return std, rho


class BaselineHead(nn.Module):
    """Shared constructor and output assembly of the five baselines (see the module docstring).

    Subclasses implement :meth:`predict` ``(fmap, vec, poses, batch_idx) -> motion``; the motion
    object has ``pmf(actor_grid=None, subsample=None)``, ``nll``, ``nll_world``, ``loss_world``.
    """

    def __init__(
        self,
        in_channels: int,
        scene_grid: BEVGrid,
        actor_grid: BEVGrid,
        num_steps: int,
        state_channels: int = 32,
        emb_channels: int = 16,
        message_channels: int = 64,
        scene_channels: int = 32,
        rounds: int = 2,
        actor_layers: int = 2,
        coordconv: bool = True,
        subsample: int = DEFAULT_SUBSAMPLE,
        train_subsample: int = 1,
        scene_grad: bool = False,
        min_std: float = 0.1,
    ) -> None:
        super().__init__()
        if rounds < 0:
            raise ValueError(f"{type(self).__name__}: rounds must be >= 0, got {rounds}")
        self.scene_grid, self.actor_grid, self.num_steps = scene_grid, actor_grid, num_steps
        self.emb_channels, self.message_channels = emb_channels, message_channels
        self.scene_channels, self.rounds = scene_channels, rounds
        self.subsample, self.train_subsample = subsample, train_subsample
        self.scene_grad, self.min_std = scene_grad, min_std
        self.encoder = ActorEncoder(
            in_channels,
            scene_grid,
            actor_grid,
            state_channels,
            message_channels,
            actor_layers,
            coordconv,
        )

    def predict(self, fmap: Tensor, vec: Tensor, poses: Tensor, batch_idx: Tensor):
        """``fmap (N, D_s, h, w)``, ``vec (N, D')`` -> the head's motion object."""
        raise NotImplementedError

    def forward(self, context: Tensor, boxes: Tensor, batch_idx: Tensor) -> HeadOutput:
        """``context (B, C, H_s, W_s)``, ``boxes (N, 5)``, ``batch_idx (N,)`` -> :class:`HeadOutput`."""
        poses = boxes[:, :3]
        fmap, vec = self.encoder(context, poses, batch_idx)
        motion = self.predict(fmap, vec, poses, batch_idx)
        p_agg = self.scene(motion, poses, batch_idx, context.shape[0])
        return HeadOutput(motion=motion, scene=p_agg, p_agg=p_agg)

    def scene(self, motion, poses: Tensor, batch_idx: Tensor, num_frames: int) -> Tensor:
        """``P_agg (B, T, H_s, W_s)`` of ``motion``'s pmf (see the module docstring)."""
        if self.training and not self.scene_grad:
            with torch.no_grad():
                pmf = motion.pmf(subsample=self.train_subsample)
                return aggregate_occupancy(
                    pmf, self.actor_grid, poses, batch_idx, self.scene_grid, num_frames
                )
        pmf = motion.pmf()
        return aggregate_occupancy(
            pmf, self.actor_grid, poses, batch_idx, self.scene_grid, num_frames
        )
