"""Trajectory-sample motion (STGAT): ``pmf`` by a per-step KDE, trained by the variety loss.

The KDE is an equal-weight Gaussian mixture of its kernels, scored like
:class:`~pedpnp.models.motion.mixture.MixtureMotion` (:class:`~pedpnp.models.motion.mixture.MixtureScoring`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor

from pedpnp.core.amp import upcast
from pedpnp.core.geometry import BEVGrid, world_to_actor
from pedpnp.models.motion.categorical import steps_mask
from pedpnp.models.motion.discretize import DEFAULT_SUBSAMPLE, kde_mixture
from pedpnp.models.motion.mixture import MixtureScoring


@dataclass(eq=False)
class SampleMotion(MixtureScoring):
    """Trajectory samples ``(N, S, T, 2)`` in each actor's frame; pmf by a per-step KDE.

    ``bandwidth`` and ``min_std`` as :func:`~pedpnp.models.motion.discretize.kde_covariance`.
    """

    samples: Tensor
    actor_grid: BEVGrid
    subsample: int = DEFAULT_SUBSAMPLE
    bandwidth: str | float = "scott"
    min_std: float = 0.05
    _cache: dict = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        self.samples = upcast(self.samples)  # scored in float32 (pedpnp.core.amp)

    def _mixture(self) -> tuple[Tensor, Tensor, Tensor]:
        """The per-step KDE as an equal-weight mixture of its kernels (:func:`kde_mixture`)."""
        per_step = self.samples.transpose(1, 2)  # (N, T, S, 2)
        return kde_mixture(per_step, self.bandwidth, self.min_std)

    def loss_world(
        self, future: Tensor, poses: Tensor, valid: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        """Variety loss: squared error per step of the sample with the lowest summed error.

        Returns ``(loss (N, T), applies (N, T))``.
        """
        applies = steps_mask(future, valid)
        y = torch.nan_to_num(world_to_actor(poses, torch.nan_to_num(future)))
        err = ((self.samples - y[:, None]) ** 2).sum(-1)  # (N, S, T)
        err = torch.where(applies[:, None], err, torch.zeros_like(err))
        best = err.sum(-1).argmin(1)  # (N,)
        loss = err[torch.arange(err.shape[0], device=err.device), best]
        return loss, applies
