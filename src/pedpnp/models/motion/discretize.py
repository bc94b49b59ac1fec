"""Densities and samples -> probability mass over the actor grid (paper appendix, "Baselines").

Every output type is scored on the same grid:

* **Gaussians and Gaussian mixtures** (SpAGNN, Social-STGCNN, MultiPath): the density is evaluated at
  ``subsample x subsample`` points inside each cell (midpoint rule: sub-cell centres), averaged, and
  multiplied by the cell area (the paper: "sample a denser grid ... average the likelihood of the
  sampling points within a grid cell, and multiply by its area").
* **Samples** (STGAT): a Gaussian kernel density estimate per step, i.e. an equal-weight mixture of
  Gaussians centred on the samples with one bandwidth matrix, discretised the same way.

Bandwidth (:func:`kde_covariance`): like ``scipy.stats.gaussian_kde``, the kernel covariance is
``factor**2`` times the unbiased sample covariance, with ``factor = n**(-1/(d+4))`` (Scott's rule;
in 2-D Silverman's rule ``(n (d+2) / 4)**(-1/(d+4))`` is the same number) or a given scalar; an
optional ``min_std`` (metres) is added in quadrature so that a collapsed sample set still has a
kernel wider than the sub-sampling spacing.

Guarantee: the returned mass per distribution is at most 1 (sub-sampling can overshoot for a
density much narrower than the sub-cell spacing; the pmf is then scaled down to total 1).
The grid convention (row with y, column with x) comes from :class:`~pedpnp.core.geometry.BEVGrid`.
Scene occupancy from any pmf is :func:`pedpnp.core.geometry.aggregate_occupancy` (re-exported here).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from pedpnp.core.amp import full_precision
from pedpnp.core.geometry import BEVGrid, aggregate_occupancy

__all__ = [
    "aggregate_occupancy",
    "cap_mass",
    "cell_nll",
    "covariance",
    "gaussian_mixture_pmf",
    "gaussian_pmf",
    "kde_covariance",
    "kde_mixture",
    "kde_pmf",
    "mixture_cell_mass",
    "subcell_axes",
]

DEFAULT_SUBSAMPLE = 5
_CHUNK_ELEMENTS = 1 << 22  # density evaluations held in memory at once
TRUNCATE = 5.0  # kernel windows: +- this many standard deviations
# Log densities are floored here before exp: exp of anything lower is subnormal or 0 in float32,
# and the CPU's vector exp takes a slow path for those inputs (10-20x per element here: a narrow,
# correlated component leaves most of its axis-aligned window below -87). Each such sub-point then
# adds e^-87 ~ 1.6e-38 instead of less: nothing any metric can see.
EXP_FLOOR = -87.0


def covariance(std: Tensor, rho: Tensor) -> Tensor:
    """``std (..., 2)`` (sigma_x, sigma_y) and correlation ``rho (...)`` -> ``(..., 2, 2)``."""
    sx, sy = std[..., 0], std[..., 1]
    off = rho * sx * sy
    return torch.stack([torch.stack([sx * sx, off], -1), torch.stack([off, sy * sy], -1)], -2)


def subcell_axes(grid: BEVGrid, subsample: int, device: torch.device | None = None) -> Tensor:
    """Metric ``x`` of the ``w * s`` sub-columns and ``y`` of the ``h * s`` sub-rows.

    Returns ``(xs (w*s,), ys (h*s,))``: sub-cell centres, cell ``[r, c]`` holding sub-rows
    ``r*s .. r*s+s-1`` and sub-columns ``c*s .. c*s+s-1``.
    """
    s = int(subsample)
    if s < 1:
        raise ValueError(f"subsample must be >= 1, got {subsample}")
    h, w = grid.shape
    rows = (torch.arange(h * s, device=device, dtype=torch.float32) + 0.5) / s
    cols = (torch.arange(w * s, device=device, dtype=torch.float32) + 0.5) / s
    xs = grid.pixel_to_world(torch.stack([torch.zeros_like(cols), cols], -1))[:, 0]
    ys = grid.pixel_to_world(torch.stack([rows, torch.zeros_like(rows)], -1))[:, 1]
    return xs, ys


def cap_mass(pmf: Tensor) -> Tensor:
    """Scale each ``(..., h, w)`` pmf down to total 1 where it exceeds 1."""
    mass = pmf.flatten(-2).sum(-1)
    return pmf / mass.clamp_min(1.0)[..., None, None]


def _block_sum(n: int, s: int, like: Tensor) -> Tensor:
    """``(n, n*s)`` 0/1 matrix: row ``i`` sums entries ``i*s .. i*s+s-1``."""
    return torch.eye(n, dtype=like.dtype, device=like.device).repeat_interleave(s, 1)


def _precision_terms(weights: Tensor, cv: Tensor, s: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Precision entries ``a, b, c`` (``[[a, b], [b, c]]``) of covariances ``cv (n, 2, 2)`` and each
    component's log weight and normaliser per sub-point, ``log_norm (n,)`` (weights ``(n,)``)."""
    det = (cv[:, 0, 0] * cv[:, 1, 1] - cv[:, 0, 1] * cv[:, 1, 0]).clamp_min(1e-20)
    a, b, c = cv[:, 1, 1] / det, -cv[:, 0, 1] / det, cv[:, 0, 0] / det  # precision
    log_norm = (
        torch.log(weights.clamp_min(1e-30))
        - math.log(2 * math.pi)
        - 0.5 * torch.log(det)
        - 2 * math.log(s)  # the mean over a cell's s*s sub-points
    )
    return a, b, c, log_norm


def gaussian_mixture_pmf(
    weights: Tensor,
    mean: Tensor,
    cov: Tensor,
    grid: BEVGrid,
    subsample: int = DEFAULT_SUBSAMPLE,
    truncate: float = TRUNCATE,
    cap: bool = True,
) -> Tensor:
    """Cell masses of Gaussian mixtures on ``grid``.

    Args:
        weights: ``(..., K)`` mixture weights (summing to 1 over K).
        mean: ``(..., K, 2)`` component means in the grid's frame (metres).
        cov: ``(..., K, 2, 2)`` component covariances (positive definite).
        subsample: sub-points per cell along each axis.
        truncate: each component is evaluated on the sub-points of a window of whole cells
            covering ``+- truncate`` marginal standard deviations around its mean (components are
            sorted by width and chunked; a chunk's window fits its widest component, not the
            widest component of each mixture), or the whole grid when that is smaller; 5 sigma
            leaves out under 1e-5 of the mass. Beyond it the pmf is exactly 0: score a point
            there with :func:`mixture_cell_mass`.
        cap: scale a pmf whose mass exceeds 1 down to 1 (module docstring, "Guarantee").

    Returns ``(..., h, w)``. Cost grows with the components' window areas, not with ``K`` times
    the sub-grid: a mixture of narrow components costs what its components cover.
    """
    lead, k = weights.shape[:-1], weights.shape[-1]
    h, w = grid.shape
    s = int(subsample)
    m = math.prod(lead)
    if m == 0 or k == 0:
        return mean.new_zeros(*lead, h, w)
    xs, ys = subcell_axes(grid, s, mean.device)
    xs, ys = xs.to(mean.dtype), ys.to(mean.dtype)
    mu = mean.reshape(m * k, 2)
    cv = cov.reshape(m * k, 2, 2)
    a, b, c, log_norm = _precision_terms(weights.reshape(m * k), cv, s)
    row = torch.arange(m, device=mu.device).repeat_interleave(k)  # mixture of each component
    sd_x = cv[:, 0, 0].detach().sqrt()
    sd_y = cv[:, 1, 1].detach().sqrt()
    width = torch.maximum(sd_x, sd_y)
    order = torch.argsort(width)
    sd_x, sd_y, width = sd_x[order].tolist(), sd_y[order].tolist(), width[order].tolist()

    def cells(sd: float, n: int) -> int:
        """Cells per side (at most ``n``) that hold +- ``truncate`` sd around any mean."""
        return min(math.ceil(2 * truncate * sd / grid.resolution) + 1, n)

    flat = mean.new_zeros(m * h * w)
    total, i, per_cell = m * k, 0, s * s
    while i < total:
        # components i.. are sorted by width: the chunk is sized by the widest one it may hold
        n = max(1, _CHUNK_ELEMENTS // (cells(width[i], h) * cells(width[i], w) * per_cell))
        last = width[min(total, i + n) - 1]
        n = min(n, max(1, _CHUNK_ELEMENTS // (cells(last, h) * cells(last, w) * per_cell)))
        sel = order[i : i + n]
        half_y, half_x = truncate * max(sd_y[i : i + n]), truncate * max(sd_x[i : i + n])
        cy, cx = cells(max(sd_y[i : i + n]), h), cells(max(sd_x[i : i + n]), w)
        mu_c = mu[sel]
        # window of whole cells from the cell of mean - half, kept inside the grid
        c0 = torch.floor((mu_c[:, 0].detach() - half_x - grid.x_min) / grid.resolution).long()
        r0 = torch.floor((mu_c[:, 1].detach() - half_y - grid.y_min) / grid.resolution).long()
        c0, r0 = c0.clamp(0, w - cx), r0.clamp(0, h - cy)
        cols = (c0 * s)[:, None] + torch.arange(cx * s, device=mu.device)  # (n, cx*s) sub-columns
        rows = (r0 * s)[:, None] + torch.arange(cy * s, device=mu.device)  # (n, cy*s) sub-rows
        dx = xs[cols] - mu_c[:, 0, None]
        dy = ys[rows] - mu_c[:, 1, None]
        # log density, built in one buffer: log_norm - (a dx^2 + c dy^2) / 2 - b dx dy
        val = (-0.5 * a[sel, None] * dx * dx)[:, None, :] + (
            log_norm[sel, None] - 0.5 * c[sel, None] * dy * dy
        )[:, :, None]
        val = val.addcmul_((-b[sel, None] * dy)[:, :, None], dx[:, None, :])
        val = val.clamp_min_(EXP_FLOOR).exp_()
        if s > 1:  # (n, cy, cx) cell sums, as two matmuls with 0/1 block matrices: on this CPU
            # 3 to 5x faster than a strided .sum over the sub-point axes, which dominated eval
            with full_precision(val.device):  # autocast would run these in bf16
                val = _block_sum(cy, s, val) @ val @ _block_sum(cx, s, val).T
        cr = r0[:, None] + torch.arange(cy, device=mu.device)
        cc = c0[:, None] + torch.arange(cx, device=mu.device)
        cell = (row[sel, None, None] * h + cr[:, :, None]) * w + cc[:, None, :]
        flat = flat.scatter_add(0, cell.flatten(), val.flatten())
        i += n
    pmf = flat.reshape(*lead, h, w) * grid.resolution**2
    return cap_mass(pmf) if cap else pmf


def mixture_cell_mass(
    weights: Tensor,
    mean: Tensor,
    cov: Tensor,
    grid: BEVGrid,
    points: Tensor,
    subsample: int = DEFAULT_SUBSAMPLE,
) -> Tensor:
    """Mass of the cell holding each point, by the sub-sampling rule of :func:`gaussian_mixture_pmf`
    but with no truncation: every component is evaluated on that cell's ``s x s`` sub-points.

    ``weights (..., K)``, ``mean (..., K, 2)``, ``cov (..., K, 2, 2)``, ``points (..., 2)`` ->
    ``(...,)``; 0 where the point is off the grid. Cost ``(..., K, s*s)``: it scores targets that
    lie beyond every component's window, where the pmf holds exactly 0.
    """
    s = int(subsample)
    h, w = grid.shape
    rc = grid.pixel_index(points).clamp_min(0)
    r, c = rc[..., 0].clamp_max(h - 1), rc[..., 1].clamp_max(w - 1)
    off = (torch.arange(s, device=points.device, dtype=points.dtype) + 0.5) / s
    x = grid.x_min + (c[..., None].to(points.dtype) + off) * grid.resolution  # (..., s)
    y = grid.y_min + (r[..., None].to(points.dtype) + off) * grid.resolution  # (..., s)
    dx = x[..., None, None, :] - mean[..., :, 0, None, None]  # (..., K, 1, s)
    dy = y[..., None, :, None] - mean[..., :, 1, None, None]  # (..., K, s, 1)
    det = (cov[..., 0, 0] * cov[..., 1, 1] - cov[..., 0, 1] * cov[..., 1, 0]).clamp_min(1e-20)
    a, b, cc = (
        v[..., None, None]
        for v in (cov[..., 1, 1] / det, -cov[..., 0, 1] / det, cov[..., 0, 0] / det)
    )
    q = a * dx * dx + cc * dy * dy + 2 * b * dx * dy  # (..., K, s, s)
    log_w = torch.log(weights.clamp_min(1e-30)) - math.log(2 * math.pi) - 0.5 * torch.log(det)
    dens = torch.exp(log_w[..., None, None] - 0.5 * q).mean((-1, -2)).sum(-1)
    mass = dens * grid.resolution**2
    return torch.where(grid.contains(points), mass, torch.zeros_like(mass))


def gaussian_pmf(
    mean: Tensor, cov: Tensor, grid: BEVGrid, subsample: int = DEFAULT_SUBSAMPLE
) -> Tensor:
    """Cell masses of single Gaussians: ``mean (..., 2)``, ``cov (..., 2, 2)`` -> ``(..., h, w)``."""
    weights = mean.new_ones(*mean.shape[:-1], 1)
    return gaussian_mixture_pmf(weights, mean[..., None, :], cov[..., None, :, :], grid, subsample)


def kde_covariance(
    samples: Tensor, bandwidth: str | float = "scott", min_std: float = 0.0
) -> Tensor:
    """Kernel covariance of ``samples (..., S, 2)`` -> ``(..., 2, 2)`` (see the module docstring).

    ``bandwidth``: ``"scott"``, ``"silverman"`` or a scalar factor (as ``gaussian_kde``'s
    ``bw_method``); ``min_std`` metres are added in quadrature on the diagonal.
    """
    n, d = samples.shape[-2], samples.shape[-1]
    if n < 2:
        raise ValueError("kde_covariance: need at least 2 samples")
    if bandwidth == "scott":
        factor = n ** (-1.0 / (d + 4))
    elif bandwidth == "silverman":
        factor = (n * (d + 2) / 4.0) ** (-1.0 / (d + 4))
    elif isinstance(bandwidth, int | float):
        factor = float(bandwidth)
    else:
        raise ValueError(f"kde_covariance: unknown bandwidth {bandwidth!r}")
    centred = samples - samples.mean(-2, keepdim=True)
    with full_precision(samples.device):  # autocast would run the product in bf16
        cov = centred.transpose(-1, -2) @ centred / (n - 1)
    eye = torch.eye(d, device=samples.device, dtype=samples.dtype)
    return factor**2 * cov + min_std**2 * eye


def kde_pmf(
    samples: Tensor,
    grid: BEVGrid,
    subsample: int = DEFAULT_SUBSAMPLE,
    bandwidth: str | float = "scott",
    min_std: float = 0.0,
) -> Tensor:
    """KDE of ``samples (..., S, 2)`` discretised on ``grid`` -> ``(..., h, w)``."""
    return gaussian_mixture_pmf(*kde_mixture(samples, bandwidth, min_std), grid, subsample)


def kde_mixture(
    samples: Tensor, bandwidth: str | float = "scott", min_std: float = 0.0
) -> tuple[Tensor, Tensor, Tensor]:
    """The KDE of ``samples (..., S, 2)`` as an equal-weight mixture of its kernels:
    ``weights (..., S)``, ``mean (..., S, 2)`` (the samples), ``cov (..., S, 2, 2)``."""
    cov = kde_covariance(samples, bandwidth, min_std)
    s = samples.shape[-2]
    weights = samples.new_full((*samples.shape[:-1],), 1.0 / s)
    covs = cov[..., None, :, :].expand(*samples.shape[:-1], 2, 2)
    return weights, samples, covs


def cell_nll(
    pmf: Tensor, grid: BEVGrid, targets: Tensor, eps: float = 1e-30
) -> tuple[Tensor, Tensor]:
    """NLL of the cell holding each target, as :meth:`CategoricalMotion.nll` scores it.

    ``pmf (N, T, h, w)``, ``targets (N, T, 2)`` in the actor frame -> ``(nll (N, T), inside (N, T))``
    with ``nll = -log(max(p, eps))`` inside the grid and 0 outside.
    """
    n, t, h, w = pmf.shape
    rc = grid.pixel_index(targets)
    inside = grid.contains(targets)
    flat = (rc[..., 0].clamp(0, h - 1) * w + rc[..., 1].clamp(0, w - 1)).long()
    p = pmf.reshape(n, t, h * w).gather(2, flat[..., None])[..., 0]
    nll = -torch.log(p.clamp_min(eps))
    return torch.where(inside, nll, torch.zeros_like(nll)), inside
