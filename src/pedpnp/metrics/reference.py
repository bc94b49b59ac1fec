"""The constant-velocity reference forecast (docs/design.md, Metrics): an oracle on the ground-truth
velocity at t0, scored by the motion metrics on the same pairs as a model
(:class:`~pedpnp.metrics.motion.MotionAtRecall`'s ``reference``). The suite
(:class:`~pedpnp.metrics.suite.PnPMetrics`) scores it from the batches' ``gt_velocity`` with a sigma
fitted on the training split, into the ``reference_cv_*`` keys (docs/metrics.md).
"""

from __future__ import annotations

import torch
from torch import Tensor

from pedpnp.core.geometry import BEVGrid
from pedpnp.models.motion.discretize import gaussian_pmf


def constant_velocity_pmf(
    velocity: Tensor,
    sigma: Tensor,
    dt: float,
    grid: BEVGrid,
    subsample: int = 5,
    origin: Tensor | None = None,
) -> Tensor:
    """``(N, T, h, w)`` cell masses of ``N(x0 + v t dt, sigma_t^2 I)`` on ``grid`` per step
    ``t = 1..T``.

    Args:
        velocity: ``(N, 2)`` velocity at t0 in each actor's frame (m/s).
        origin: ``(N, 2)`` start ``x0`` in each actor's frame (None: the actor at the origin).
        sigma: ``(T,)`` isotropic standard deviation per step (metres, > 0), e.g. from
            :func:`fit_cv_sigma`.
        dt: seconds per step.
        grid: the actor grid; mass beyond it is cut (a pmf sums to at most 1), as for any
            Gaussian head (:func:`~pedpnp.models.motion.discretize.gaussian_pmf`).
    """
    t = torch.arange(1, sigma.shape[0] + 1, device=velocity.device, dtype=velocity.dtype)
    mean = velocity[:, None, :] * (t * dt)[None, :, None]  # (N, T, 2)
    if origin is not None:
        mean = mean + origin.to(mean)[:, None, :]
    eye = torch.eye(2, device=velocity.device, dtype=velocity.dtype)
    cov = (sigma.to(velocity) ** 2)[:, None, None] * eye  # (T, 2, 2)
    return gaussian_pmf(mean, cov.expand(*mean.shape[:2], 2, 2), grid, subsample)


def fit_cv_sigma(
    velocity: Tensor, start: Tensor, future: Tensor, valid: Tensor, dt: float, floor: float = 0.05
) -> Tensor:
    """``(T,)`` maximum-likelihood isotropic sigma per step of the constant-velocity forecast.

    ``velocity (N, 2)``, ``start (N, 2)`` the t0 positions, ``future (N, T, 2)`` and ``valid
    (N, T)`` (any one frame: the errors' norms do not depend on it). For a 2-D isotropic Gaussian
    the MLE is ``sigma_t^2 = mean |e|^2 / 2`` over the valid pairs of step ``t``, ``e`` the error
    of ``start + v t dt``; at least ``floor`` metres, and ``floor`` for a step with no pair.
    """
    t = torch.arange(1, future.shape[1] + 1, device=future.device, dtype=torch.float64)
    pred = start.double()[:, None] + velocity.double()[:, None] * (t * dt)[None, :, None]
    sq = ((future.double() - pred) ** 2).sum(-1)
    ok = valid.bool() & torch.isfinite(sq)
    n = ok.sum(0)
    var = torch.where(ok, sq, torch.zeros_like(sq)).sum(0) / (2 * n.clamp_min(1))
    return torch.where(n > 0, var.sqrt(), torch.zeros_like(var)).clamp_min(floor)
