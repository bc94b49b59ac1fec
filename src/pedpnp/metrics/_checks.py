"""Input checks shared by the metrics: NaN and out-of-range inputs fail loudly, never silently;
and the one helper that reads a ``cat`` state."""

from __future__ import annotations

import torch
from torch import Tensor


def check_finite(name: str, x: Tensor) -> None:
    """Raise ``ValueError`` when ``x`` holds NaN or +-inf (one reduction pass)."""
    if x.numel() and x.is_floating_point() and not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name}: input holds NaN or Inf")


def check_probabilities(name: str, x: Tensor) -> None:
    """Raise ``ValueError`` unless every entry of ``x`` is a number in ``[0, 1]``.

    NaN fails the test (``min``/``max`` propagate NaN), so this is one ``aminmax`` pass.
    """
    if x.numel() == 0:
        return
    lo, hi = torch.aminmax(x.detach().reshape(-1))
    lo_f, hi_f = float(lo), float(hi)
    if lo_f != lo_f or hi_f != hi_f:  # NaN
        raise ValueError(f"{name}: probabilities hold NaN")
    if lo_f < 0.0 or hi_f > 1.0:
        raise ValueError(f"{name}: probabilities must lie in [0, 1], got [{lo_f}, {hi_f}]")


def bin_index(probs: Tensor, num_bins: int) -> Tensor:
    """Equal-width bin ``floor(p * num_bins)`` of probabilities in [0, 1] (checked by the caller),
    1.0 in the top bin: int32, same shape. The reliability bins of ``OccupancyCalibration``;
    ``OccupancyAP`` bins in logit space instead (:func:`logit_bin_index`), since equal-width bins
    lump a confident model's scores (nearly all below 1e-4) into the first bin.

    The product is taken in float64 so the bin of a float32 score is exactly that of its real
    value (in float32, ~2e-4 of the scores would round up across a 1e-4-wide bin's edge);
    truncation equals ``floor`` for non-negative values.
    """
    return (probs.double() * num_bins).int().clamp_(max=num_bins - 1)


def check_binary(name: str, x: Tensor) -> None:
    """Raise ``ValueError`` unless every entry of ``x`` is 0 or 1 (bool always passes).

    One reduction pass: ``aminmax`` for integer dtypes (in ``[0, 1]`` means 0/1), and for floating
    dtypes one ``x * (x - 1) != 0`` test (zero exactly for 0 and 1; NaN, +-inf and fractions fail).
    """
    if x.numel() == 0 or x.dtype == torch.bool:
        return
    x = x.detach()
    if x.is_floating_point() or x.is_complex():
        bad = bool((x * (x - 1) != 0).any())
    else:
        lo, hi = torch.aminmax(x.reshape(-1))
        bad = int(lo) < 0 or int(hi) > 1
    if bad:
        lo, hi = torch.aminmax(x.reshape(-1).real.double())  # only on failure: for the message
        raise ValueError(
            f"{name}: target must hold only 0 and 1 (bool, integer or float {{0, 1}}), "
            f"got values in [{float(lo)}, {float(hi)}]"
        )


def logit_bin_index(probs: Tensor, num_bins: int, logit_max: float) -> Tensor:
    """Bin of probabilities in [0, 1] (checked by the caller) on a grid uniform in logit space:
    ``floor((clamp(logit(p), -L, L) + L) * num_bins / (2 L))`` with ``L = logit_max``, top index
    ``num_bins - 1``: int32, same shape.

    Bin ``k`` holds ``logit(p)`` in ``[-L + k w, -L + (k + 1) w)``, ``w = 2 L / num_bins``; the bottom
    bin also takes everything below ``-L`` (``p = 0`` included) and the top bin everything from
    ``L - w`` up (``p = 1`` included). The logit is ``log(p / (1 - p))`` in float64: ``1 - p`` is
    exact for ``p >= 1/2`` (Sterbenz) and within 1.1e-16 relative below, so this is as accurate as
    ``log(p) - log1p(-p)`` at one transcendental instead of two; ``p = 0`` gives ``-inf`` and
    ``p = 1`` gives ``+inf``, which the clamp sends to the end bins. Monotone non-decreasing in
    ``p``, so ``p >= logit_bin_edges(...)[k]`` exactly when the bin is ``>= k``.
    """
    x = probs.detach().double()
    z = torch.div(x, 1.0 - x).log_()  # a new tensor: never writes into ``probs``
    half = float(logit_max)
    z.clamp_(-half, half).add_(half).mul_(num_bins / (2.0 * half))
    return z.int().clamp_(max=num_bins - 1)  # truncation is floor: z >= 0 here


def logit_bin_edges(
    num_bins: int, logit_max: float, device: torch.device | str | None = None
) -> Tensor:
    """Lower edges in probability space of the bins of :func:`logit_bin_index`: float64
    ``(num_bins,)``, ascending, ``edges[0] = 0`` and ``edges[k] ~ sigmoid(-L + k w)``.

    Each edge is the smallest float64 ``p`` with ``logit_bin_index(p) >= k`` (the sigmoid, then
    nudged by a few ulps against the bin function itself), so a score is at least ``edges[k]``
    exactly when its bin is ``>= k``, whatever the rounding of the logit.
    """
    k = torch.arange(num_bins, device=device)
    w = 2.0 * float(logit_max) / num_bins
    edges = torch.sigmoid(-float(logit_max) + k.double() * w)
    zero, one = torch.zeros_like(edges), torch.ones_like(edges)
    for _ in range(1000):  # a handful of ulps in practice
        low = logit_bin_index(edges, num_bins, logit_max) < k  # edge still in the bin below
        below = torch.nextafter(edges, zero)
        high = (logit_bin_index(below, num_bins, logit_max) >= k) & (k > 0)  # could go lower
        if not bool((low | high).any()):
            break
        edges = torch.where(low, torch.nextafter(edges, one), torch.where(high, below, edges))
    else:  # pragma: no cover - the bin function is monotone
        raise RuntimeError("logit_bin_edges: edges did not converge")
    edges[0] = 0.0
    return edges


def cat_state(value: list[Tensor] | Tensor, device: torch.device) -> Tensor:
    """A ``cat`` state as one tensor: the list of updates concatenated (before a DDP sync) or the
    synced tensor itself; an empty 1-D tensor on ``device`` when nothing was added."""
    if isinstance(value, list):
        return torch.cat(value) if value else torch.zeros(0, device=device)
    return value
