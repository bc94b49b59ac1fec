"""Gaussian-mixture motion: gaussian_nll against scipy, the cell NLL against a brute-force midpoint rule."""

import math

import numpy as np
import pytest
import torch
from scipy.stats import multivariate_normal

from pedpnp.core.geometry import BEVGrid
from pedpnp.models.motion.mixture import MixtureMotion, gaussian_nll

GRID = BEVGrid.centred(16, 16, 0.5)


def brute_cell_nll(weights, means, covs, target, s: int = 5) -> float:
    """-log of the mixture's scipy pdf averaged over the s x s sub-points of the target's cell."""
    r, c = GRID.pixel_index(np.asarray(target))
    pts = [
        (GRID.x_min + (c + (j + 0.5) / s) * 0.5, GRID.y_min + (r + (i + 0.5) / s) * 0.5)
        for i in range(s)
        for j in range(s)
    ]
    dens = sum(
        w * multivariate_normal(m, v).pdf(pts).mean()
        for w, m, v in zip(weights, means, covs, strict=True)
    )
    return -math.log(dens * 0.25)


def test_gaussian_nll_matches_scipy():
    g = torch.Generator().manual_seed(0)
    target = torch.randn(5, 2, generator=g, dtype=torch.float64)
    mean = torch.randn(5, 2, generator=g, dtype=torch.float64)
    std = 0.2 + torch.rand(5, 2, generator=g, dtype=torch.float64)
    rho = torch.rand(5, generator=g, dtype=torch.float64) * 1.8 - 0.9
    got = gaussian_nll(target, mean, std, rho)
    for i in range(5):
        sx, sy, r = std[i, 0].item(), std[i, 1].item(), rho[i].item()
        cov = np.array([[sx * sx, r * sx * sy], [r * sx * sy, sy * sy]])
        want = -multivariate_normal(mean[i].numpy(), cov).logpdf(target[i].numpy())
        assert got[i].item() == pytest.approx(want, rel=1e-9)


def test_far_tail_target_scores_its_density_not_the_floor():
    # one narrow Gaussian (0.15 m) at the origin; a target 1.8 m away is 12 sigma out, beyond
    # the pmf's 5-sigma window: the pmf's cell is 0, the NLL still is the density's
    logits = torch.zeros(1, 1, dtype=torch.float64)
    mean = torch.zeros(1, 1, 2, 2, dtype=torch.float64)
    std = torch.full((1, 1, 2, 2), 0.15, dtype=torch.float64)
    rho = torch.zeros(1, 1, 2, dtype=torch.float64)
    motion = MixtureMotion(logits, mean, std, rho, GRID)
    targets = torch.tensor([[[0.1, 0.05], [1.8, 0.05]]], dtype=torch.float64)
    nll, inside = motion.nll(targets)
    r, c = GRID.pixel_index(targets[0, 1])
    assert inside.all() and motion.pmf()[0, 1, r, c] == 0
    cov = np.diag([0.15**2, 0.15**2])
    for t in range(2):
        want = brute_cell_nll([1.0], [np.zeros(2)], [cov], targets[0, t].numpy())
        assert nll[0, t].item() == pytest.approx(want, rel=1e-6)
    assert 20 < nll[0, 1].item() < 69  # finite, above the near target's, below -log(1e-30)
