"""The constant-velocity reference: its pmf on the actor grid and the fit of its sigma."""

from __future__ import annotations

import pytest
import torch

from pedpnp.core.geometry import BEVGrid
from pedpnp.metrics.reference import constant_velocity_pmf, fit_cv_sigma

GRID = BEVGrid.centred(40, 40, 0.5)  # +-10 m


def test_pmf_is_centred_on_the_extrapolation():
    v = torch.tensor([[1.0, 0.0], [0.0, -2.0]], dtype=torch.float64)
    sigma = torch.tensor([0.3, 0.6, 0.9], dtype=torch.float64)
    pmf = constant_velocity_pmf(v, sigma, 0.5, GRID)
    assert pmf.shape == (2, 3, 40, 40)
    mass = pmf.flatten(2).sum(-1)
    torch.testing.assert_close(mass, torch.ones_like(mass), atol=1e-3, rtol=0)
    centres = GRID.cell_centres().double()
    mean = (pmf[..., None] * centres).sum((2, 3)) / mass[..., None]
    t = torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)[None, :, None] * 0.5
    torch.testing.assert_close(mean, v[:, None] * t, atol=0.02, rtol=0)
    spread = (pmf * ((centres - mean[:, :, None, None]) ** 2).sum(-1)).sum((2, 3))
    # E|x - mu|^2 = 2 sigma^2, plus the cells' own variance (2 * res^2 / 12)
    want = 2 * sigma**2 + 2 * 0.5**2 / 12
    torch.testing.assert_close(spread, want.expand(2, 3), rtol=0.05, atol=0.01)


def test_sigma_fit_recovers_the_noise():
    g = torch.Generator().manual_seed(0)
    n, steps, dt = 20000, 4, 0.4
    v = torch.randn(n, 2, generator=g)
    start = torch.randn(n, 2, generator=g)
    true = torch.tensor([0.1, 0.3, 0.5, 0.7])
    t = torch.arange(1, steps + 1) * dt
    future = start[:, None] + v[:, None] * t[None, :, None]
    future = future + torch.randn(n, steps, 2, generator=g) * true[None, :, None]
    valid = torch.rand(n, steps, generator=g) < 0.9
    future[~valid] = float("nan")  # invalid steps are never read
    got = fit_cv_sigma(v, start, future, valid, dt)
    assert got.tolist() == pytest.approx(true.tolist(), rel=0.03)
    none = fit_cv_sigma(v, start, future, torch.zeros_like(valid), dt, floor=0.2)
    assert none.tolist() == pytest.approx([0.2] * steps)
