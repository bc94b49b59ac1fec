"""Input checks shared by the metrics: NaN and out-of-range inputs fail loudly, never silently."""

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
    1.0 in the top bin: int32, same shape.

    The product is taken in float64 so the bin of a float32 score is exactly that of its real
    value (in float32, ~2e-4 of the scores would round up across a 1e-4-wide bin's edge);
    truncation equals ``floor`` for non-negative values.
    """
    return (probs.double() * num_bins).int().clamp_(max=num_bins - 1)
