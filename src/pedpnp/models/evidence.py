"""The detector's evidence below the operating point, as a future occupancy map.

The operating point drops every detection scoring under its threshold; the pedestrians behind
those scores are the ones the scene node is meant to recover. This module turns what the cut
drops into a per-step occupancy map that can be fused with ``P_agg``, so an evaluation can ask
whether that evidence carries information at all (``python -m pedpnp.cli.evidence``): if adding it
to ``P_agg`` does not find the missed pedestrians better, no scene node reading the same detector
can either.

* :func:`subthreshold_evidence`: the detector's cell probabilities before NMS, zeroed at and above
  the threshold, spread for each future step over a disc whose radius is how far a pedestrian
  walks at ``speed`` by then (mass-preserving: a disc of ones over its cell count).
* :func:`fuse`: ``1 - (1 - P_agg)(1 - min(1, w E))``, a noisy-or that leaves ``P_agg`` unchanged at
  ``w = 0`` and never lowers it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor


def disc_kernels(radii: Sequence[float]) -> Tensor:
    """``(T, 1, k, k)`` float32 kernels, one per radius (in cells): the cells whose centre lies
    within the radius of the centre cell, each ``1 / count`` (each kernel sums to 1; radius < 1 is
    the identity). ``k = 2 ceil(max radius) + 1``."""
    if any(not math.isfinite(r) or r < 0 for r in radii):
        raise ValueError(f"disc_kernels: radii must be finite and >= 0, got {list(radii)}")
    reach = math.ceil(max(radii, default=0.0))
    offs = torch.arange(-reach, reach + 1, dtype=torch.float64)
    d2 = offs[:, None] ** 2 + offs[None, :] ** 2  # (k, k) squared cell distances
    r = torch.tensor(list(radii), dtype=torch.float64)
    inside = (d2[None] <= r[:, None, None] ** 2).double()  # (T, k, k); the centre always
    return (inside / inside.sum((1, 2), keepdim=True)).float()[:, None]


def step_radii(speed: float, num_steps: int, dt: float, resolution: float) -> list[float]:
    """Radii in cells of the discs of :func:`subthreshold_evidence`: ``speed * t * dt /
    resolution`` for steps ``t = 1..num_steps``."""
    return [speed * t * dt / resolution for t in range(1, num_steps + 1)]


def subthreshold_evidence(logits: Tensor, threshold: float, radii: Sequence[float]) -> Tensor:
    """``(B, T, H, W)``: the detector's probabilities ``sigmoid(logits (B, H, W))`` below
    ``threshold`` (those at or above it are kept detections' cells and become 0), spread for step
    ``t`` by the disc of ``radii[t]`` cells (:func:`disc_kernels`; zero padding, so mass spread
    off the grid is lost). One convolution for all steps."""
    if logits.ndim != 3:
        raise ValueError(
            f"subthreshold_evidence: logits must be (B, H, W), got {tuple(logits.shape)}"
        )
    p = torch.sigmoid(logits.float())
    below = torch.where(p < threshold, p, torch.zeros_like(p))
    kernels = disc_kernels(radii).to(p.device)
    return F.conv2d(below[:, None], kernels, padding=kernels.shape[-1] // 2)


def fuse(agg: Tensor, evidence: Tensor, weight: float) -> Tensor:
    """Noisy-or of ``agg`` and ``weight * evidence`` (clamped to [0, 1]), both ``(B, T, H, W)``."""
    if agg.shape != evidence.shape:
        raise ValueError(f"fuse: agg {tuple(agg.shape)} vs evidence {tuple(evidence.shape)}")
    if not math.isfinite(weight) or weight < 0:
        raise ValueError(f"fuse: weight must be finite and >= 0, got {weight}")
    e = (weight * evidence).clamp(0.0, 1.0)
    return 1.0 - (1.0 - agg.clamp(0.0, 1.0)) * (1.0 - e)
