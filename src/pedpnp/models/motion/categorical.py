"""Categorical motion over the actor grid and what every head returns.

* :class:`CategoricalMotion`: per-step softmax over the actor grid (FCN, SA-GNN); its pmf is exact.
* :class:`GridMotion`: the same with the baselines' ``pmf``/``loss_world`` signatures (DRF-Net).
* :class:`HeadOutput`: motion, scene occupancy and ``P_agg`` of a prediction head.
* :func:`steps_mask`: which ``(N, T)`` steps a motion loss counts (shared by every motion type).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from pedpnp.core.amp import upcast
from pedpnp.core.geometry import BEVGrid, world_to_actor


@dataclass
class CategoricalMotion:
    """Per-actor, per-step categorical distributions over the ``h_I x w_I`` actor grid.

    ``logits (N, T, h_I, w_I)``; the distribution at each ``(n, t)`` is a softmax over all cells.
    """

    logits: Tensor
    actor_grid: BEVGrid

    def __post_init__(self) -> None:
        self.logits = upcast(self.logits)  # scored in float32 (pedpnp.core.amp)

    def log_pmf(self) -> Tensor:
        """``(N, T, h_I, w_I)`` log probabilities."""
        n, t, h, w = self.logits.shape
        return torch.log_softmax(self.logits.reshape(n, t, h * w), -1).reshape(n, t, h, w)

    def pmf(self, actor_grid: BEVGrid | None = None) -> Tensor:
        """``(N, T, h_I, w_I)`` probabilities in each actor's frame (exact for this head)."""
        if actor_grid is not None and actor_grid != self.actor_grid:
            raise ValueError(
                f"CategoricalMotion: asked for pmf on {actor_grid}, head predicts {self.actor_grid}"
            )
        return self.log_pmf().exp()

    def nll(self, targets: Tensor) -> tuple[Tensor, Tensor]:
        """NLL of ``targets (N, T, 2)`` given in each actor's frame.

        Returns ``(nll (N, T), inside (N, T))``: the NLL of the cell containing each target, and
        whether the target lies on the grid at all (``nll`` is 0 where it does not).
        """
        n, t, h, w = self.logits.shape
        rc = self.actor_grid.pixel_index(targets)  # (N, T, 2)
        inside = self.actor_grid.contains(targets)
        flat = (rc[..., 0].clamp(0, h - 1) * w + rc[..., 1].clamp(0, w - 1)).long()
        logp = self.log_pmf().reshape(n, t, h * w).gather(2, flat[..., None])[..., 0]
        return torch.where(inside, -logp, torch.zeros_like(logp)), inside

    def nll_world(self, future: Tensor, poses: Tensor) -> tuple[Tensor, Tensor]:
        """:meth:`nll` of ego-frame ``future (N, T, 2)`` for actors at ``poses (N, 3)``."""
        return self.nll(world_to_actor(poses, future))

    def loss_world(self, future: Tensor, poses: Tensor) -> tuple[Tensor, Tensor]:
        """Training loss per (actor, step) and where it applies: the categorical NLL.

        Every motion type implements this (Gaussian heads: their density NLL; sample heads: the
        variety loss), so the LightningModule trains any head the same way.
        """
        return self.nll_world(future, poses)


class GridMotion(CategoricalMotion):
    """:class:`CategoricalMotion` with the baselines' signatures (its pmf is exact)."""

    def pmf(self, actor_grid: BEVGrid | None = None, subsample: int | None = None) -> Tensor:
        """``(N, T, h, w)``; ``subsample`` is ignored (nothing to integrate)."""
        return super().pmf(actor_grid)

    def loss_world(
        self, future: Tensor, poses: Tensor, valid: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        """Categorical NLL per step (DRF-Net's loss); where the target leaves the grid it is 0."""
        nll, inside = self.nll_world(torch.nan_to_num(future), poses)
        applies = inside & steps_mask(future, valid)
        return torch.where(applies, nll, torch.zeros_like(nll)), applies


@dataclass
class HeadOutput:
    """What every prediction head returns: ``motion`` (with ``pmf``/``nll``), ``scene``
    occupancy probabilities ``(B, T, H_s, W_s)``, and ``p_agg``, the aggregation of the actor pmfs
    into the scene grid (the same tensor as ``scene`` for heads without a scene node), so that
    evaluation never recomputes it."""

    motion: CategoricalMotion
    scene: Tensor
    p_agg: Tensor


def steps_mask(future: Tensor, valid: Tensor | None) -> Tensor:
    """Which ``(N, T)`` steps count: ``valid`` if given, else every finite step."""
    finite = torch.isfinite(future).all(-1)
    return finite if valid is None else finite & valid.bool()
