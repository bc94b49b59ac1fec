"""Scene-Actor Graph Neural Network (paper Algorithm 1) and its ablation switches, one code path.

Node states are spatial: an actor's state ``h_I (D_s, h_I, w_I)`` lives on its actor grid, the scene
state ``h_S (D_S, H_s, W_s)`` on the scene grid. Per round k:

1. actor->actor (``actor_actor``): ``m_{j->i} = F_actor(F_emb(h_i) || T_{j->i}(F_emb(h_j)))`` for every
   edge of the k-nearest/radius graph, max over neighbours, ``F_deconv`` back to the grid,
   ``h_i = U_actor(., h_i)`` (ConvGRU).
2. actor->scene (``actor_scene``): ``F_instance(h_i)`` warped into the scene frame, max over actors on
   a zero canvas, ``h_S = U_scene(., h_S)``.
3. scene->actor (``scene_actor``): ``F_scene(RoIAlign_i(h_S^{k-1}) || h_i)``, then ``F_deconv_scene``
   and ``U_actor`` again (Algorithm 1 pools the scene state of the previous round).

Outputs: ``O_actor(h_I^K)`` (``actor_layers`` 3x3 conv-GN-ReLU layers and a 1x1 conv) ->
categorical logits per future step; ``P_agg`` aggregates the actor pmfs into the scene; with a scene
node the scene occupancy is ``O_scene(h_S^K, P_agg)``, otherwise ``P_agg`` itself.

``O_scene(h_S, P_agg)`` is read as a residual on P_agg's logit:
``sigmoid(logit(clamp(P_agg, eps, 1 - eps)) + R(h_S || P_agg))`` with ``R`` a 3x3 conv-GN-ReLU and a
1x1 conv whose weights and bias start at zero, so an untrained scene node outputs P_agg (clamped to
``[scene_floor, 1 - scene_floor]``) and training moves it only where the scene loss says: above
P_agg where the detector missed a pedestrian, below it where a forecast was wrong. A scene node
that starts from a default-initialised conv (sigmoid(0) = 0.5 everywhere) spends its budget
unlearning that start and ranks worse than its own input. ``scene_grad`` (from
``loss.scene_grad_to_actors``, one rule for every head) decides whether the scene loss reaches the
actor pmfs through ``P_agg``; when false ``P_agg`` enters ``O_scene`` (and, without a scene node, the
scene output) detached, and the actor head learns from the motion loss only.

The ablation ladder of the paper is this class with switches (``conf/model/*.yaml``):
``fcn`` (all off, no CoordConv), ``fcn_coordconv``, ``sagnn_no_scene`` (actor->actor only),
``sagnn_no_s2a`` (no scene->actor), ``sagnn`` (all on).

Choices the paper leaves open (documented defaults): ``h_I^0`` is a 1x1 conv-GN-ReLU projection of
the RoI features of C concatenated with the CoordConv channels to ``state_channels``, and ``h_S^0``
the same projection of C; F_actor's input is ``F_emb(h_i) || T(F_emb(h_j))`` with ``emb_channels``
each (paper D = 192 read as 2 x 96); the vector message of ``F_scene`` is brought back to the grid
by its own ``F_deconv`` mirror; messages are vectors of ``message_channels`` (paper D' = 256).
Every warp is one ``grid_sample`` over all edges or all actors; there is no Python loop over actors.

Shared receiver (``shared_receiver=True``, the default): F_actor's first layer is a convolution over
``F_emb(h_i) || T_{j->i}(F_emb(h_j))``, and a convolution over a channel concatenation is the sum of
two: ``conv(a || b, W) = conv(a, W[:, :C]) + conv(b, W[:, C:])`` (bias once). The receiver half is
the same for every edge into ``i``, so it runs once per node ``(N, ...)`` and is gathered per edge by
``dst``; only the sender half runs per edge ``(E, ...)``. Both halves slice the one existing weight at
forward time: the parameters, state_dict and checkpoints are those of the concatenated form, which
``shared_receiver=False`` keeps (for benchmarking and as the reference). The sender half cannot be
hoisted to the nodes as well: the warp ``T_{j->i}`` (a resampling) sits between ``F_emb`` and the conv.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from pedpnp.core.amp import upcast
from pedpnp.core.geometry import (
    BEVGrid,
    actor_to_actor,
    actor_to_scene,
    aggregate_occupancy,
    frame_slots,
    rotated_roi_align,
)
from pedpnp.models.layers import (
    ConvGRU,
    VectorDecoder,
    VectorEncoder,
    conv_gn_relu,
    coord_channels,
    knn_radius_graph,
)
from pedpnp.models.motion.categorical import CategoricalMotion, HeadOutput


def two_layer_cnn(c_in: int, c_mid: int, c_out: int, final_act: bool = True) -> nn.Sequential:
    """3x3 conv-GN-ReLU, then a 3x3 conv (+ GN-ReLU); keeps the spatial size."""
    last: list[nn.Module] = [nn.Conv2d(c_mid, c_out, 3, 1, 1)]
    if final_act:
        last = [conv_gn_relu(c_mid, c_out)]
    return nn.Sequential(conv_gn_relu(c_in, c_mid), *last)


class SAGNNHead(nn.Module):
    """SA-GNN prediction head; see the module docstring. Returns a :class:`HeadOutput`."""

    def __init__(
        self,
        in_channels: int,
        scene_grid: BEVGrid,
        actor_grid: BEVGrid,
        num_steps: int,
        state_channels: int = 64,
        emb_channels: int = 32,
        message_channels: int = 128,
        scene_channels: int = 64,
        rounds: int = 2,
        neighbours: int = 6,
        radius: float = 32.0,
        coordconv: bool = True,
        actor_actor: bool = True,
        actor_scene: bool = True,
        scene_actor: bool = True,
        actor_layers: int = 2,
        scene_floor: float = 1e-4,
        shared_receiver: bool = True,
        scene_grad: bool = False,
    ) -> None:
        super().__init__()
        if actor_grid.height != actor_grid.width:
            raise ValueError(f"SAGNNHead: the actor grid must be square, got {actor_grid.shape}")
        if scene_actor and not actor_scene:
            raise ValueError("SAGNNHead: scene_actor needs the scene node (actor_scene=true)")
        if rounds < 0:
            raise ValueError(f"SAGNNHead: rounds must be >= 0, got {rounds}")
        if not 0.0 < scene_floor < 0.5:
            raise ValueError(f"SAGNNHead: scene_floor must lie in (0, 0.5), got {scene_floor}")
        self.scene_floor, self.scene_grad = scene_floor, bool(scene_grad)
        self.shared_receiver = shared_receiver
        self.scene_grid, self.actor_grid, self.num_steps = scene_grid, actor_grid, num_steps
        self.rounds, self.neighbours, self.radius = rounds, neighbours, radius
        self.coordconv, self.message_channels = coordconv, message_channels
        self.actor_actor, self.actor_scene, self.scene_actor = actor_actor, actor_scene, scene_actor
        size = actor_grid.height
        d, ds = state_channels, scene_channels
        self.actor_init = conv_gn_relu(in_channels + (2 if coordconv else 0), d, kernel=1)
        if actor_actor and rounds:
            self.f_emb = two_layer_cnn(d, emb_channels, emb_channels)
            self.f_actor = VectorEncoder(2 * emb_channels, message_channels, size)
            self.f_deconv = VectorDecoder(message_channels, d, size)
        if (actor_actor or scene_actor) and rounds:
            self.u_actor = ConvGRU(d, d)
        if actor_scene:
            self.scene_init = conv_gn_relu(in_channels, ds, kernel=1)
            if rounds:
                self.f_instance = two_layer_cnn(d, ds, ds)
                self.u_scene = ConvGRU(ds, ds)
            self.o_scene = nn.Sequential(
                conv_gn_relu(ds + num_steps, ds), nn.Conv2d(ds, num_steps, 1)
            )
            nn.init.zeros_(self.o_scene[-1].weight)  # the residual starts at 0: scene = P_agg
            nn.init.zeros_(self.o_scene[-1].bias)
        if scene_actor and rounds:
            self.f_scene = VectorEncoder(ds + d, message_channels, size)
            self.f_deconv_scene = VectorDecoder(message_channels, d, size)
        o_actor = [conv_gn_relu(d, d) for _ in range(actor_layers)]
        self.o_actor = nn.Sequential(*o_actor, nn.Conv2d(d, num_steps, 1))

    # -- message passing ---------------------------------------------------------------------
    def _actor_to_actor(self, h: Tensor, poses: Tensor, src: Tensor, dst: Tensor) -> Tensor:
        emb = self.f_emb(h)
        agg = h.new_zeros(h.shape[0], self.message_channels)
        if src.numel():
            warped = actor_to_actor(emb[src], poses[src], poses[dst], self.actor_grid)
            msg = self._f_actor(emb, warped, dst)  # (E, D')
            agg = agg.scatter_reduce(
                0, dst[:, None].expand_as(msg), msg, "amax", include_self=False
            )
        return self.u_actor(self.f_deconv(agg), h)

    def _f_actor(self, emb: Tensor, warped: Tensor, dst: Tensor) -> Tensor:
        """``F_actor(F_emb(h_i) || T_{j->i}(F_emb(h_j)))`` per edge.

        ``emb (N, C, S, S)`` (``F_emb`` of every node), ``warped (E, C, S, S)`` (the senders'
        embeddings in their receivers' frames), ``dst (E,)`` -> messages ``(E, D')``. With
        ``shared_receiver`` the first conv is split along its input channels (receiver half once per
        node, gathered by ``dst``; sender half per edge; bias once) -- the same function of the same
        parameters as the concatenated form, up to float rounding.
        """
        if not self.shared_receiver:
            return self.f_actor(torch.cat([emb.index_select(0, dst), warped], 1))
        conv, rest = self.f_actor.net[0], self.f_actor.net[1:]
        c = emb.shape[1]
        w = conv.weight  # (D', 2C, k, k): [:, :C] sees the receiver, [:, C:] the warped sender
        args = (conv.stride, conv.padding, conv.dilation, conv.groups)
        receiver = F.conv2d(emb, w[:, :c], conv.bias, *args)  # (N, D', s, s)
        sender = F.conv2d(warped, w[:, c:], None, *args)  # (E, D', s, s)
        return rest(receiver.index_select(0, dst) + sender)  # ReLU and the later layers

    def _actor_to_scene(self, h: Tensor, poses: Tensor, batch_idx: Tensor, h_s: Tensor) -> Tensor:
        inst = self.f_instance(h)
        warped = actor_to_scene(inst, self.actor_grid, poses, self.scene_grid)  # (N, D_S, Hs, Ws)
        # max over each frame's actors on a zero canvas: pad actors per frame, one amax
        slots, n_max = frame_slots(batch_idx, h_s.shape[0])
        padded = warped.new_zeros(h_s.shape[0], n_max + 1, *warped.shape[1:])
        padded[batch_idx, slots] = warped
        canvas = padded.amax(1)
        return self.u_scene(canvas, h_s)

    def _scene_to_actor(self, h: Tensor, poses: Tensor, batch_idx: Tensor, h_s: Tensor) -> Tensor:
        roi = rotated_roi_align(h_s, self.scene_grid, poses, batch_idx, self.actor_grid)
        msg = self.f_scene(torch.cat([roi, h], 1))
        return self.u_actor(self.f_deconv_scene(msg), h)

    def forward(self, context: Tensor, boxes: Tensor, batch_idx: Tensor) -> HeadOutput:
        """``context (B, C, H_s, W_s)``, ``boxes (N, 5)``, ``batch_idx (N,)`` -> :class:`HeadOutput`."""
        poses = boxes[:, :3]
        n, b = boxes.shape[0], context.shape[0]
        h_s = self.scene_init(context) if self.actor_scene else None
        if n == 0:  # GroupNorm refuses empty batches
            logits = context.new_zeros(0, self.num_steps, *self.actor_grid.shape)
            if self.actor_scene:  # the scene rounds still run, on empty canvases
                for _ in range(self.rounds):
                    h_s = self.u_scene(torch.zeros_like(h_s), h_s)
        else:
            feats = rotated_roi_align(context, self.scene_grid, poses, batch_idx, self.actor_grid)
            if self.coordconv:
                feats = torch.cat(
                    [feats, coord_channels(self.actor_grid, n, feats.device).to(feats)], 1
                )
            h = self.actor_init(feats)
            if self.actor_actor and self.rounds:
                src, dst = knn_radius_graph(poses[:, :2], batch_idx, self.neighbours, self.radius)
            for _ in range(self.rounds):
                if self.actor_actor:
                    h = self._actor_to_actor(h, poses, src, dst)
                if self.actor_scene:
                    h_s_new = self._actor_to_scene(h, poses, batch_idx, h_s)
                    if self.scene_actor:
                        h = self._scene_to_actor(h, poses, batch_idx, h_s)
                    h_s = h_s_new
            logits = self.o_actor(h)
        motion = CategoricalMotion(logits, self.actor_grid)
        p_agg = aggregate_occupancy(
            motion.pmf(), self.actor_grid, poses, batch_idx, self.scene_grid, b
        )
        p_in = p_agg if self.scene_grad else p_agg.detach()  # the scene loss's way to the pmfs
        if not self.actor_scene:
            return HeadOutput(motion=motion, scene=p_in, p_agg=p_agg)
        residual = upcast(self.o_scene(torch.cat([h_s, p_in.to(h_s.dtype)], 1)))
        scene = torch.sigmoid(torch.logit(p_in.float(), eps=self.scene_floor) + residual)
        return HeadOutput(motion=motion, scene=scene, p_agg=p_agg)
