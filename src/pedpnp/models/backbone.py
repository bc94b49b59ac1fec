"""Two-stream PIXOR-style backbone: a LiDAR stream and a map stream fused by a conv header.

Each stream is four residual blocks (paper: LiDAR 2, 2, 3, 6 layers of 32, 64, 128, 256 filters;
map 2, 2, 3, 3 layers of 16, 32, 64, 128 filters; strides 1, 2, 2, 2). A block is ``L`` 3x3
conv-GroupNorm-ReLU layers, the first strided, with one skip connection around the block (a 1x1
projection where shape changes; :class:`~pedpnp.models.layers.ResidualBlock`). The stream output is the multi-resolution concatenation at 4x
down-sampling: blocks 1-2 average-pooled to it, block 3 as is, block 4 bilinearly up-sampled. The
header is ``header_layers`` 3x3 convs of ``header_width`` filters; its output is the scene context
``C`` of shape ``(B, header_width, H/4, W/4)``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from pedpnp.models.layers import ResidualBlock, conv_gn_relu


class Stream(nn.Module):
    """Four residual blocks and their multi-resolution concatenation at 4x down-sampling."""

    def __init__(
        self, c_in: int, widths: Sequence[int], layers: Sequence[int], strides: Sequence[int]
    ) -> None:
        super().__init__()
        if not len(widths) == len(layers) == len(strides) == 4:
            raise ValueError("Stream: widths, layers and strides need 4 entries each")
        blocks, c = [], c_in
        for w, n, s in zip(widths, layers, strides, strict=True):
            blocks.append(ResidualBlock(c, w, n, s))
            c = w
        self.blocks = nn.ModuleList(blocks)
        self.out_channels = sum(widths)
        self.strides = [math.prod(strides[: i + 1]) for i in range(4)]

    def forward(self, x: Tensor) -> Tensor:
        """``(B, c_in, H, W)`` -> ``(B, sum(widths), H/4, W/4)``."""
        outs = []
        for block in self.blocks:
            x = block(x)
            outs.append(x)
        size = (x.shape[-2] * self.strides[-1] // 4, x.shape[-1] * self.strides[-1] // 4)
        fused = []
        for o, s in zip(outs, self.strides, strict=True):
            if s < 4:
                o = F.avg_pool2d(o, 4 // s)
            elif s > 4:
                o = F.interpolate(o, size=size, mode="bilinear", align_corners=False)
            fused.append(o)
        return torch.cat(fused, 1)


class TwoStreamBackbone(nn.Module):
    """``backbone(lidar, map) -> C``; see the module docstring for the architecture."""

    def __init__(
        self,
        lidar_channels: int,
        map_channels: int,
        lidar_widths: Sequence[int] = (32, 64, 128, 256),
        lidar_layers: Sequence[int] = (2, 2, 3, 6),
        map_widths: Sequence[int] = (16, 32, 64, 128),
        map_layers: Sequence[int] = (2, 2, 3, 3),
        strides: Sequence[int] = (1, 2, 2, 2),
        header_width: int = 256,
        header_layers: int = 4,
    ) -> None:
        super().__init__()
        if math.prod(strides[:3]) != 4:
            raise ValueError(
                f"TwoStreamBackbone: strides {list(strides)} must down-sample block 3 by 4"
            )
        self.lidar = Stream(lidar_channels, lidar_widths, lidar_layers, strides)
        self.map = Stream(map_channels, map_widths, map_layers, strides)
        c = self.lidar.out_channels + self.map.out_channels
        header = []
        for _ in range(header_layers):
            header.append(conv_gn_relu(c, header_width))
            c = header_width
        self.header = nn.Sequential(*header)
        self.out_channels = header_width
        self.stride = 4

    def forward(self, lidar: Tensor, map_raster: Tensor) -> Tensor:
        """``(B, Z*S, H, W)``, ``(B, M, H, W)`` -> ``C`` ``(B, header_width, H/4, W/4)``."""
        if lidar.shape[-1] % 8 or lidar.shape[-2] % 8:
            raise ValueError(
                f"TwoStreamBackbone: input grid {tuple(lidar.shape[-2:])} must be divisible by 8"
            )
        return self.header(torch.cat([self.lidar(lidar), self.map(map_raster)], 1))
