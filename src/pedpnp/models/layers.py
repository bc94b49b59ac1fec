"""Reusable layers of the backbone and every head, one home.

* Convolutions: :func:`group_norm`, :func:`conv_gn_relu`, :class:`ResidualBlock` (backbone, heads).
* Recurrent update: :class:`ConvGRU` (SA-GNN's ``U_actor`` / ``U_scene``).
* Grid <-> vector: :class:`VectorEncoder` (F_actor / F_scene, the baselines' actor encoder) and
  its transposed mirror :class:`VectorDecoder` (F_deconv).
* Vectors: :func:`mlp`.
* Actor-grid features: :func:`coord_channels` (CoordConv).
* Interaction graph: :func:`knn_radius_graph` (k nearest within a radius, per frame, batched).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from pedpnp.core.geometry import BEVGrid


def group_norm(channels: int, max_groups: int = 32) -> nn.GroupNorm:
    """GroupNorm with the largest group count <= ``max_groups`` that divides ``channels``."""
    return nn.GroupNorm(math.gcd(channels, max_groups), channels)


def conv_gn_relu(c_in: int, c_out: int, stride: int = 1, kernel: int = 3) -> nn.Sequential:
    """``kernel`` x ``kernel`` conv (no bias) + GroupNorm + ReLU."""
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, kernel, stride, kernel // 2, bias=False),
        group_norm(c_out),
        nn.ReLU(inplace=True),
    )


class ResidualBlock(nn.Module):
    """``layers`` conv-GN-ReLU layers (first one strided) with a skip around the whole block."""

    def __init__(self, c_in: int, c_out: int, layers: int, stride: int) -> None:
        super().__init__()
        if layers < 1:
            raise ValueError(f"ResidualBlock: layers must be >= 1, got {layers}")
        body = [conv_gn_relu(c_in, c_out, stride)]
        body += [conv_gn_relu(c_out, c_out) for _ in range(layers - 2)]
        last = [nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False), group_norm(c_out)]
        self.body = nn.Sequential(*body, *last) if layers > 1 else nn.Sequential(*body)
        self.skip: nn.Module = (
            nn.Identity()
            if stride == 1 and c_in == c_out
            else nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False), group_norm(c_out))
        )

    def forward(self, x: Tensor) -> Tensor:
        return F.relu(self.body(x) + self.skip(x))


class ConvGRU(nn.Module):
    """Convolutional GRU: ``h' = (1 - z) h + z tanh(W [x, r h])`` with 3x3 gates."""

    def __init__(self, in_channels: int, hidden_channels: int, kernel: int = 3) -> None:
        super().__init__()
        self.gates = nn.Conv2d(
            in_channels + hidden_channels, 2 * hidden_channels, kernel, 1, kernel // 2
        )
        self.cand = nn.Conv2d(
            in_channels + hidden_channels, hidden_channels, kernel, 1, kernel // 2
        )

    def forward(self, x: Tensor, h: Tensor) -> Tensor:
        """``x (N, C_in, H, W)``, ``h (N, C_h, H, W)`` -> ``(N, C_h, H, W)``."""
        z, r = torch.sigmoid(self.gates(torch.cat([x, h], 1))).chunk(2, 1)
        n = torch.tanh(self.cand(torch.cat([x, r * h], 1)))
        return (1 - z) * h + z * n


def paper_shape(size: int) -> list[tuple[int, int, int, int]]:
    """``(kernel, stride, padding, in_size)`` of F_actor's three layers at an actor grid of ``size``.

    The paper's kernels 8, 8, 3 / strides 4, 4, 1 / paddings 2, 0, 0 reduce 64 to 1; on smaller grids
    the 2nd and 3rd layers get just enough padding to keep one output cell; on larger ones an adaptive
    pooling finishes the reduction.
    """
    layers, s = [], size
    for k, st, p in ((8, 4, 2), (8, 4, 0), (3, 1, 0)):
        if s + 2 * p < k:
            p = math.ceil((k - s) / 2)
        layers.append((k, st, p, s))
        s = (s + 2 * p - k) // st + 1
    return layers


class VectorEncoder(nn.Module):
    """F_actor / F_scene: a strided 3-layer CNN from ``(C_in, S, S)`` to a ``C_out`` vector."""

    def __init__(self, in_channels: int, out_channels: int, size: int) -> None:
        super().__init__()
        self.shape = paper_shape(size)
        mods: list[nn.Module] = []
        c = in_channels
        for i, (k, st, p, _) in enumerate(self.shape):
            mods.append(nn.Conv2d(c, out_channels, k, st, p))
            if i < 2:
                mods.append(nn.ReLU(inplace=True))
            c = out_channels
        self.net = nn.Sequential(*mods, nn.AdaptiveAvgPool2d(1), nn.Flatten())

    def forward(self, x: Tensor) -> Tensor:
        """``(E, C_in, S, S)`` -> ``(E, C_out)``."""
        return self.net(x)


class VectorDecoder(nn.Module):
    """F_deconv: transposed convs mirroring :class:`VectorEncoder`, ``C_in`` vector -> ``(C_out, S, S)``."""

    def __init__(self, in_channels: int, out_channels: int, size: int) -> None:
        super().__init__()
        shape = paper_shape(size)
        k3, _, p3, s2 = shape[2]
        self.pooled = s2 + 2 * p3 - k3 + 1  # the last encoder layer's output size
        layers: list[nn.Module] = []
        cur = self.pooled
        for i, (k, st, p, target) in enumerate(reversed(shape)):
            op = target - ((cur - 1) * st - 2 * p + k)
            if not 0 <= op < st and op != 0:
                raise ValueError(f"F_deconv cannot mirror F_actor at actor grid size {size}")
            last = i == len(shape) - 1
            c_out = out_channels if last else in_channels
            layers.append(nn.ConvTranspose2d(in_channels, c_out, k, st, p, output_padding=op))
            if not last:
                layers.append(nn.ReLU(inplace=True))
            cur = target
        self.net = nn.Sequential(*layers)

    def forward(self, v: Tensor) -> Tensor:
        """``(N, C_in)`` -> ``(N, C_out, S, S)``."""
        x = v[:, :, None, None].expand(-1, -1, self.pooled, self.pooled)
        return self.net(x)


def mlp(c_in: int, c_hidden: int, c_out: int, layers: int = 2) -> nn.Sequential:
    """``layers`` linear layers with ReLU between them."""
    mods: list[nn.Module] = []
    c = c_in
    for _ in range(layers - 1):
        mods += [nn.Linear(c, c_hidden), nn.ReLU()]
        c = c_hidden
    mods.append(nn.Linear(c, c_out))
    return nn.Sequential(*mods)


def coord_channels(actor_grid: BEVGrid, n: int, device: torch.device) -> Tensor:
    """CoordConv channels ``(n, 2, h_I, w_I)``: actor-frame x and y of each cell, in [-1, 1]."""
    xy = actor_grid.cell_centres(device)  # (h, w, 2)
    lo = torch.tensor([actor_grid.x_min, actor_grid.y_min], device=device)
    hi = torch.tensor([actor_grid.x_max, actor_grid.y_max], device=device)
    return (2 * (xy - lo) / (hi - lo) - 1).permute(2, 0, 1)[None].expand(n, -1, -1, -1)


def knn_radius_graph(
    xy: Tensor, batch_idx: Tensor, k: int = 6, radius: float = 32.0
) -> tuple[Tensor, Tensor]:
    """Directed edges ``src -> dst``: ``src`` is among the ``k`` nearest actors of ``dst`` in the
    same frame and closer than ``radius`` metres (paper: k = 6, 32 m). No self-loops.

    ``xy (N, 2)``, ``batch_idx (N,)`` -> ``(src (E,), dst (E,))``, sorted by ``dst``. One ``(N, N)``
    distance matrix for the whole batch; frames are kept apart by masking.
    """
    n = xy.shape[0]
    empty = torch.zeros(0, dtype=torch.long, device=xy.device)
    if n < 2 or k < 1:
        return empty, empty
    d = torch.cdist(xy.float(), xy.float())
    other = batch_idx[:, None] != batch_idx[None, :]
    d = d.masked_fill(other | torch.eye(n, dtype=torch.bool, device=xy.device), float("inf"))
    kk = min(k, n - 1)
    dist, nbr = d.topk(kk, dim=1, largest=False)  # (N, kk) nearest per receiver
    keep = dist < radius
    dst = torch.arange(n, device=xy.device)[:, None].expand(-1, kk)[keep]
    return nbr[keep], dst
