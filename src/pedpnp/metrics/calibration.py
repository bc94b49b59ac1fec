"""Scene-occupancy calibration: reliability diagram, ACE and MCE from per-bin sums."""

from __future__ import annotations

import torch
from torch import Tensor
from torchmetrics import Metric

from pedpnp.metrics._checks import bin_index, check_probabilities


def calibration_errors(count: Tensor, pos: Tensor, conf_sum: Tensor) -> dict[str, Tensor]:
    """ACE and MCE (percent) from per-bin ``count``, positive count and confidence sum ``(..., nb)``.

    For every non-empty bin ``b``: ``accuracy_b = pos_b / count_b`` (the observed frequency of
    occupancy) and ``confidence_b = conf_sum_b / count_b`` (the mean predicted probability).
    ``ACE = 100 * mean_b |accuracy_b - confidence_b|`` over the non-empty bins, unweighted (a bin with
    one pixel weighs as much as one with a million); ``MCE = 100 * max_b |...|``. Both are NaN
    where every bin is empty. Returns ``ace (...)``, ``mce (...)``, ``accuracy (..., nb)`` and
    ``confidence (..., nb)`` (NaN in empty bins), all float64.
    """
    n = count.double()
    filled = n > 0
    nan = torch.full_like(n, float("nan"))
    accuracy = torch.where(filled, pos.double() / n.clamp_min(1.0), nan)
    confidence = torch.where(filled, conf_sum.double() / n.clamp_min(1.0), nan)
    gap = torch.where(filled, (accuracy - confidence).abs(), torch.zeros_like(n))
    k = filled.sum(-1)
    any_filled = k > 0
    ace = torch.where(
        any_filled,
        gap.sum(-1) / k.clamp_min(1),
        torch.full_like(k, float("nan"), dtype=torch.float64),
    )
    mce = torch.where(any_filled, gap.amax(-1), torch.full_like(ace, float("nan")))
    return {"ace": 100.0 * ace, "mce": 100.0 * mce, "accuracy": accuracy, "confidence": confidence}


class OccupancyCalibration(Metric):
    """Reliability of scene-occupancy probabilities per future step, over every valid pixel.

    Bins are ``num_bins`` equal-width intervals ``[k/n, (k+1)/n)`` of the predicted probability
    (1.0 goes in the top bin, 0.0 in the bottom one). States, all ``sum``-reduced ``(T, num_bins)``:
    ``count`` (pixels), ``pos`` (occupied pixels) and ``conf_sum`` (float64 sum of their
    probabilities), so memory is constant in the number of pixels (unlike torchmetrics'
    ``BinaryCalibrationError``, which keeps every sample).

    ``compute()`` returns, float64, ACE and MCE in percent (see :func:`calibration_errors`):
    ``ace``/``mce`` over all steps pooled (the bins of every step summed first: one reliability
    diagram for the whole horizon), ``ace_final``/``mce_final`` at the last step,
    ``ace_per_step``/``mce_per_step`` ``(T,)``, and the pooled diagram ``bin_accuracy``,
    ``bin_confidence`` ``(nb,)`` (NaN in empty bins), ``bin_count`` ``(nb,)``. Nothing counted:
    ACE and MCE are NaN. NaN or out-of-range probabilities raise ``ValueError``.
    """

    is_differentiable = False
    higher_is_better = False
    full_state_update = False

    count: Tensor
    pos: Tensor
    conf_sum: Tensor

    def __init__(self, num_steps: int, num_bins: int = 10, **kwargs) -> None:
        super().__init__(**kwargs)
        if num_steps < 1 or num_bins < 1:
            raise ValueError("OccupancyCalibration: num_steps and num_bins must be positive")
        self.num_steps, self.num_bins = int(num_steps), int(num_bins)
        shape = (self.num_steps, self.num_bins)
        self.add_state("count", torch.zeros(shape, dtype=torch.long), dist_reduce_fx="sum")
        self.add_state("pos", torch.zeros(shape, dtype=torch.long), dist_reduce_fx="sum")
        self.add_state("conf_sum", torch.zeros(shape, dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, probs: Tensor, target: Tensor, valid_mask: Tensor | None = None) -> None:
        """Add ``probs`` ``(B, T, H, W)`` in [0, 1] against ``target`` ``(B, T, H, W)`` {0, 1};
        ``valid_mask`` (broadcastable bool) drops pixels where False."""
        if probs.ndim != 4 or probs.shape[1] != self.num_steps:
            raise ValueError(
                f"OccupancyCalibration: probs must be (B, {self.num_steps}, H, W), "
                f"got {tuple(probs.shape)}"
            )
        if target.shape != probs.shape:
            raise ValueError(f"OccupancyCalibration: target {tuple(target.shape)} != probs")
        check_probabilities("OccupancyCalibration", probs)
        T, nb = self.num_steps, self.num_bins
        dev = self.count.device
        probs = probs.detach().to(dev)
        idx = bin_index(probs, nb) + (torch.arange(T, device=dev, dtype=torch.int32) * nb).view(
            1, T, 1, 1
        )
        positive = target.detach().to(dev).bool()
        if valid_mask is not None:
            keep = torch.broadcast_to(valid_mask.detach().to(dev).bool(), probs.shape)
            idx, probs, positive = idx[keep], probs[keep], positive[keep]
        idx, size = idx.reshape(-1), T * nb
        self.count += torch.bincount(idx, minlength=size).view(T, nb)
        self.pos += torch.bincount(idx[positive.reshape(-1)], minlength=size).view(T, nb)
        conf = torch.bincount(idx, weights=probs.reshape(-1).double(), minlength=size)
        self.conf_sum += conf.view(T, nb)

    def compute(self) -> dict[str, Tensor]:
        """See the class docstring."""
        per_step = calibration_errors(self.count, self.pos, self.conf_sum)
        pooled = calibration_errors(self.count.sum(0), self.pos.sum(0), self.conf_sum.sum(0))
        return {
            "ace": pooled["ace"],
            "mce": pooled["mce"],
            "ace_final": per_step["ace"][-1],
            "mce_final": per_step["mce"][-1],
            "ace_per_step": per_step["ace"],
            "mce_per_step": per_step["mce"],
            "bin_accuracy": pooled["accuracy"],
            "bin_confidence": pooled["confidence"],
            "bin_count": self.count.sum(0),
        }
