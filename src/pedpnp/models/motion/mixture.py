"""Gaussian-mixture motion, scored on the actor grid through :mod:`pedpnp.models.motion.discretize`.

* :func:`gaussian_nll`: the bivariate-normal NLL every Gaussian head trains with.
* :class:`MixtureScoring`: ``pmf``/``nll``/``nll_world`` of any per-step Gaussian mixture (also the
  base of :class:`~pedpnp.models.motion.samples.SampleMotion`, whose KDE is one).
* :class:`MixtureMotion`: a Gaussian mixture per future step (K = 1: SpAGNN, Social-STGCNN; MultiPath
  subclasses it with its anchor loss). ``pmf`` by dense sub-sampling; trained by the mixture NLL.

``nll`` scores the target's cell like :class:`~pedpnp.models.motion.categorical.CategoricalMotion`
does, so the evaluation NLL is comparable across output types. ``loss_world`` accepts an optional
``valid (N, T)`` mask; without it every step counts (the module masks the returned per-step loss).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import Tensor

from pedpnp.core.amp import upcast
from pedpnp.core.geometry import BEVGrid, world_to_actor
from pedpnp.models.motion.categorical import steps_mask
from pedpnp.models.motion.discretize import (
    DEFAULT_SUBSAMPLE,
    cap_mass,
    covariance,
    gaussian_mixture_pmf,
    mixture_cell_mass,
)


def gaussian_nll(target: Tensor, mean: Tensor, std: Tensor, rho: Tensor) -> Tensor:
    """Bivariate-normal NLL of ``target (..., 2)``: ``mean, std (..., 2)``, ``rho (...)`` -> ``(...)``."""
    z = (target - mean) / std
    one_m = (1 - rho * rho).clamp_min(1e-6)
    quad = (z[..., 0] ** 2 + z[..., 1] ** 2 - 2 * rho * z[..., 0] * z[..., 1]) / one_m
    return math.log(2 * math.pi) + torch.log(std).sum(-1) + 0.5 * torch.log(one_m) + 0.5 * quad


class MixtureScoring:
    """``pmf``/``nll``/``nll_world`` of a Gaussian mixture per step, with a per-(grid, subsample)
    pmf cache; subclasses say which mixture (:meth:`_mixture`)."""

    actor_grid: BEVGrid
    subsample: int
    _cache: dict

    def _mixture(self) -> tuple[Tensor, Tensor, Tensor]:
        """``weights (N, T, K)``, ``mean (N, T, K, 2)``, ``cov (N, T, K, 2, 2)`` in the actor frame."""
        raise NotImplementedError

    def _cached_mixture(self) -> tuple[Tensor, Tensor, Tensor]:
        """:meth:`_mixture`, built once for the pmf and the NLL."""
        if "mixture" not in self._cache:
            self._cache["mixture"] = self._mixture()
        return self._cache["mixture"]

    def _raw_pmf(self, grid: BEVGrid, subsample: int) -> Tensor:
        """``(N, T, h, w)`` before the mass cap (cached)."""
        key = ("raw", grid, subsample)
        if key not in self._cache:
            mix = self._cached_mixture()
            self._cache[key] = gaussian_mixture_pmf(*mix, grid, subsample, cap=False)
        return self._cache[key]

    def pmf(self, actor_grid: BEVGrid | None = None, subsample: int | None = None) -> Tensor:
        """``(N, T, h, w)`` cell masses on ``actor_grid`` (default: the head's), each <= 1 in total."""
        key = (actor_grid or self.actor_grid, subsample or self.subsample)
        if key not in self._cache:
            self._cache[key] = cap_mass(self._raw_pmf(*key))
        return self._cache[key]

    def nll(self, targets: Tensor) -> tuple[Tensor, Tensor]:
        """Cell NLL of actor-frame ``targets (N, T, 2)`` -> ``(nll (N, T), inside (N, T))``.

        The mass of the target's cell by the pmf's sub-sampling rule and with the pmf's mass cap,
        but without its 5-sigma windows (:func:`mixture_cell_mass`): a target in the far tail
        of every component scores its density, not the ``eps`` floor of an empty cell.
        """
        grid, s = self.actor_grid, self.subsample
        mass = self._raw_pmf(grid, s).flatten(2).sum(-1)  # (N, T)
        p = mixture_cell_mass(*self._cached_mixture(), grid, targets, s) / mass.clamp_min(1.0)
        inside = grid.contains(targets)
        nll = -torch.log(p.clamp_min(1e-30))
        return torch.where(inside, nll, torch.zeros_like(nll)), inside

    def nll_world(self, future: Tensor, poses: Tensor) -> tuple[Tensor, Tensor]:
        """:meth:`nll` of ego-frame ``future (N, T, 2)`` for actors at ``poses (N, 3)``."""
        return self.nll(world_to_actor(poses, future))


@dataclass(eq=False)
class MixtureMotion(MixtureScoring):
    """A Gaussian mixture per step with trajectory-level weights, in each actor's frame.

    ``logits (N, K)`` mixture weights (shared by all steps, as MultiPath's trajectory modes),
    ``mean (N, K, T, 2)``, ``std (N, K, T, 2)``, ``rho (N, K, T)``.
    """

    logits: Tensor
    mean: Tensor
    std: Tensor
    rho: Tensor
    actor_grid: BEVGrid
    subsample: int = DEFAULT_SUBSAMPLE
    _cache: dict = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:  # scored in float32 (pedpnp.core.amp)
        self.logits, self.mean = upcast(self.logits), upcast(self.mean)
        self.std, self.rho = upcast(self.std), upcast(self.rho)

    def _mixture(self) -> tuple[Tensor, Tensor, Tensor]:
        t = self.mean.shape[2]
        weights = torch.softmax(self.logits, -1)[:, None, :].expand(-1, t, -1)  # (N, T, K)
        mean = self.mean.transpose(1, 2)  # (N, T, K, 2)
        cov = covariance(self.std, self.rho).transpose(1, 2)  # (N, T, K, 2, 2)
        return weights, mean, cov

    def component_nll(self, targets: Tensor) -> Tensor:
        """``(N, K, T)`` NLL of actor-frame ``targets (N, T, 2)`` under each component."""
        return gaussian_nll(targets[:, None], self.mean, self.std, self.rho)

    def loss_world(
        self, future: Tensor, poses: Tensor, valid: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        """Per-step mixture NLL ``-log sum_k pi_k N(y_t; mu_kt, Sigma_kt)`` (K = 1: Gaussian NLL).

        Returns ``(loss (N, T), applies (N, T))``; non-finite targets do not apply.
        """
        applies = steps_mask(future, valid)
        y = torch.nan_to_num(world_to_actor(poses, torch.nan_to_num(future)))
        log_pi = torch.log_softmax(self.logits, -1)[:, :, None]  # (N, K, 1)
        loss = -torch.logsumexp(log_pi - self.component_nll(y), 1)
        return torch.where(applies, loss, torch.zeros_like(loss)), applies
