"""Discretisation of densities and samples against scipy: CDF rectangles, gaussian_kde, P_agg mass."""

import numpy as np
import pytest
import torch
from scipy.stats import gaussian_kde, multivariate_normal

from pedpnp.core.geometry import BEVGrid
from pedpnp.models.motion.discretize import (
    aggregate_occupancy,
    cell_nll,
    covariance,
    gaussian_mixture_pmf,
    gaussian_pmf,
    kde_covariance,
    kde_pmf,
    mixture_cell_mass,
)

GRID = BEVGrid.centred(16, 16, 0.5, offset_x=1.0)


def rectangle_masses(mean: np.ndarray, cov: np.ndarray, grid: BEVGrid) -> np.ndarray:
    """``(h, w)`` exact cell probabilities from the bivariate normal CDF (rows: y, columns: x)."""
    xe = np.linspace(grid.x_min, grid.x_max, grid.width + 1)
    ye = np.linspace(grid.y_min, grid.y_max, grid.height + 1)
    xx, yy = np.meshgrid(xe, ye)
    cdf = multivariate_normal(mean, cov).cdf(np.stack([xx, yy], -1))
    return cdf[1:, 1:] - cdf[:-1, 1:] - cdf[1:, :-1] + cdf[:-1, :-1]


@pytest.mark.parametrize(
    ("mean", "std", "rho"),
    [
        ((0.7, -0.4), (0.5, 0.8), 0.5),
        ((2.3, 1.1), (1.0, 0.6), -0.7),
        ((-1.0, 0.2), (0.45, 0.45), 0),
    ],
)
def test_gaussian_cell_masses_match_the_cdf_rectangles(mean, std, rho):
    cov = covariance(torch.tensor(std, dtype=torch.float64), torch.tensor(rho, dtype=torch.float64))
    pmf = gaussian_pmf(torch.tensor(mean, dtype=torch.float64), cov, GRID)  # default sub-sampling
    want = rectangle_masses(np.array(mean), cov.numpy(), GRID)
    assert np.abs(pmf.numpy() - want).max() < 1e-3
    # the layout follows BEVGrid: the mode sits in the cell holding the mean
    r, c = GRID.pixel_index(np.array(mean))
    assert np.unravel_index(pmf.numpy().argmax(), GRID.shape) == (r, c)


def test_mixture_is_the_weighted_sum_of_its_components():
    g = torch.Generator().manual_seed(0)
    mean = torch.randn(3, 4, 2, generator=g, dtype=torch.float64)
    cov = covariance(
        0.4 + torch.rand(3, 4, 2, generator=g, dtype=torch.float64),
        torch.rand(3, 4, generator=g, dtype=torch.float64) - 0.5,
    )
    w = torch.softmax(torch.randn(3, 4, generator=g, dtype=torch.float64), -1)
    mix = gaussian_mixture_pmf(w, mean, cov, GRID)
    parts = gaussian_pmf(mean, cov, GRID)  # (3, 4, h, w)
    assert torch.allclose(mix, (w[..., None, None] * parts).sum(1), atol=1e-12)


def test_kde_matches_scipy_gaussian_kde_integrated_numerically():
    rng = np.random.default_rng(3)
    pts = rng.multivariate_normal([1.0, 0.5], [[1.0, 0.4], [0.4, 0.5]], size=50)
    kde = gaussian_kde(pts.T)  # Scott's rule
    cov = kde_covariance(torch.from_numpy(pts))
    assert np.allclose(cov.numpy(), kde.covariance, rtol=1e-10)
    pmf = kde_pmf(torch.from_numpy(pts), GRID).numpy()
    # reference: scipy's density on a fine 20 x 20 midpoint grid per cell, averaged
    s = 20
    h, w = GRID.shape
    xs = GRID.x_min + (np.arange(w * s) + 0.5) * GRID.resolution / s
    ys = GRID.y_min + (np.arange(h * s) + 0.5) * GRID.resolution / s
    xx, yy = np.meshgrid(xs, ys)
    dens = kde(np.stack([xx.ravel(), yy.ravel()])).reshape(h * s, w * s)
    want = dens.reshape(h, s, w, s).mean((1, 3)) * GRID.resolution**2
    assert np.abs(pmf - want).max() < 1e-3
    assert abs(pmf.sum() - want.sum()) < 1e-3


@pytest.mark.parametrize("bw", ["silverman", 0.3])
def test_kde_bandwidth_rules_follow_scipy(bw):
    pts = np.random.default_rng(1).normal(size=(30, 2))
    got = kde_covariance(torch.from_numpy(pts), bw).numpy()
    assert np.allclose(got, gaussian_kde(pts.T, bw_method=bw).covariance, rtol=1e-10)


def test_mass_inside_the_grid_never_exceeds_one():
    g = torch.Generator().manual_seed(0)
    # narrow (far below the sub-cell spacing), wide, off-grid and ordinary Gaussians
    std = torch.cat([torch.full((20, 2), 1e-3), torch.rand(60, 2, generator=g) * 3 + 0.05])
    rho = torch.rand(80, generator=g) * 1.8 - 0.9
    mean = torch.randn(80, 2, generator=g) * 5
    pmf = gaussian_pmf(mean, covariance(std, rho), GRID, subsample=2)
    assert (pmf >= 0).all() and (pmf.flatten(1).sum(1) <= 1 + 1e-6).all()
    samples = torch.randn(10, 50, 2, generator=g) * torch.rand(10, 1, 1, generator=g) * 4
    kde = kde_pmf(samples, GRID)
    assert (kde.flatten(1).sum(1) <= 1 + 1e-6).all()


def test_resampling_into_the_scene_keeps_each_actors_mass():
    scene = BEVGrid(-20.0, 20.0, -20.0, 20.0, 0.8)
    actor = BEVGrid.centred(16, 16, 0.5)
    poses = torch.tensor([[0.0, 0.0, 0.3], [5.0, -3.0, 2.0], [-8.0, 7.0, -1.2]])
    mean = torch.tensor([[[0.5, 0.0], [1.5, 0.3]]]).expand(3, -1, -1)  # (N, T, 2)
    cov = covariance(torch.full((3, 2, 2), 0.7), torch.full((3, 2), 0.2))
    pmf = gaussian_pmf(mean, cov, actor)  # (N, T, h, w)
    occ = aggregate_occupancy(pmf, actor, poses, torch.arange(3), scene, 3)  # one actor per frame
    assert torch.allclose(occ.flatten(2).sum(-1), pmf.flatten(2).sum(-1), atol=1e-4)


def test_cell_nll_reads_the_cell_of_the_target():
    pmf = torch.zeros(1, 1, *GRID.shape)
    target = torch.tensor([[[1.3, -0.8]]])
    r, c = GRID.pixel_index(target[0, 0])
    pmf[0, 0, r, c] = 0.25
    nll, inside = cell_nll(pmf, GRID, target)
    assert inside.all() and torch.allclose(nll, torch.tensor([[np.log(4.0)]], dtype=nll.dtype))
    nll, inside = cell_nll(pmf, GRID, torch.tensor([[[50.0, 0.0]]]))
    assert not inside.any() and nll.item() == 0.0


def midpoint_cell_mass(weights, mean, cov, grid: BEVGrid, point, s: int) -> float:
    """Brute force: the mixture's scipy pdf averaged over the s x s sub-points of point's cell."""
    r, c = grid.pixel_index(np.asarray(point))
    total = 0.0
    for i in range(s):
        for j in range(s):
            x = grid.x_min + (c + (j + 0.5) / s) * grid.resolution
            y = grid.y_min + (r + (i + 0.5) / s) * grid.resolution
            total += sum(
                wk * multivariate_normal(mk, ck).pdf([x, y])
                for wk, mk, ck in zip(weights, mean, cov, strict=True)
            )
    return total / s**2 * grid.resolution**2


def test_narrow_and_wide_components_of_one_mixture_match_the_cdf_rectangles():
    # a narrow and a wide component in one mixture: each gets a window of its own width
    mean = torch.tensor([[1.2, -0.3], [-2.0, 1.5]], dtype=torch.float64)
    cov = covariance(
        torch.tensor([[0.3, 0.4], [2.5, 1.8]], dtype=torch.float64),
        torch.tensor([0.6, -0.3], dtype=torch.float64),
    )
    w = torch.tensor([0.3, 0.7], dtype=torch.float64)
    pmf = gaussian_mixture_pmf(w, mean, cov, GRID)
    want = sum(
        float(w[k]) * rectangle_masses(mean[k].numpy(), cov[k].numpy(), GRID) for k in range(2)
    )
    assert np.abs(pmf.numpy() - want).max() < 3e-3


def test_mixture_cell_mass_is_the_untruncated_midpoint_rule():
    g = torch.Generator().manual_seed(3)
    mean = torch.randn(5, 3, 2, generator=g, dtype=torch.float64) * 2
    cov = covariance(
        0.1 + 0.3 * torch.rand(5, 3, 2, generator=g, dtype=torch.float64),
        torch.rand(5, 3, generator=g, dtype=torch.float64) * 1.6 - 0.8,
    )
    w = torch.softmax(torch.randn(5, 3, generator=g, dtype=torch.float64), -1)
    points = torch.rand(5, 2, generator=g, dtype=torch.float64) * 6 - torch.tensor([2.0, 3.0])
    points[0] = torch.tensor([4.9, 3.9], dtype=torch.float64)  # 7+ sigma from mixture 0's means
    got = mixture_cell_mass(w, mean, cov, GRID, points, subsample=3)
    assert GRID.contains(points).all()
    for i in range(5):
        want = midpoint_cell_mass(
            w[i].numpy(), mean[i].numpy(), cov[i].numpy(), GRID, points[i].numpy(), 3
        )
        assert got[i].item() == pytest.approx(want, rel=1e-9, abs=1e-300)
    # where the windows cover the cell the pmf holds the same mass; where they do not, the
    # pmf is 0 and the untruncated mass is beyond 5 sigma of every component (tiny, not 0)
    pmf = gaussian_mixture_pmf(w, mean, cov, GRID, subsample=3)
    rc = GRID.pixel_index(points)
    cells = pmf[torch.arange(5), rc[:, 0], rc[:, 1]]
    covered = cells > 0
    assert 2 <= covered.sum() < 5
    assert torch.allclose(cells[covered], got[covered], rtol=1e-4)
    assert ((got[~covered] > 0) & (got[~covered] < 1e-6)).all()
    off = mixture_cell_mass(
        w[:1], mean[:1], cov[:1], GRID, torch.tensor([[50.0, 0.0]], dtype=torch.float64)
    )
    assert off.item() == 0.0


def test_mixture_pmf_gradients_match_finite_differences():
    # scene_grad=True trains through the pmf (in-place exp and addcmul in its buffer)
    g = torch.Generator().manual_seed(1)
    grid = BEVGrid.centred(8, 8, 0.5)
    mean = torch.randn(2, 3, 2, generator=g, dtype=torch.float64).requires_grad_()
    std = (0.3 + torch.rand(2, 3, 2, generator=g, dtype=torch.float64)).requires_grad_()
    rho = (torch.rand(2, 3, generator=g, dtype=torch.float64) - 0.5).requires_grad_()
    w = torch.softmax(torch.randn(2, 3, generator=g, dtype=torch.float64), -1).requires_grad_()

    def pmf(w, m, s, r):
        return gaussian_mixture_pmf(w, m, covariance(s, r), grid, 2, cap=False)

    assert torch.autograd.gradcheck(pmf, (w, mean, std, rho))
