"""Scene-occupancy average precision per future step, from score histograms."""

from __future__ import annotations

import math

import torch
from torch import Tensor
from torchmetrics import Metric

from pedpnp.metrics._checks import (
    check_binary,
    check_probabilities,
    logit_bin_edges,
    logit_bin_index,
)


def binned_average_precision(pos_hist: Tensor, neg_hist: Tensor) -> Tensor:
    """AP from score histograms; ``(..., num_bins)`` counts over ascending score bins (any edges).

    Thresholds are the bin lower edges visited from the top bin down (a pixel is predicted positive
    at the lower edge of bin ``k`` when its bin index is ``>= k``), so this is exactly
    scikit-learn's ``average_precision_score`` of the scores quantised to their bins (each bin one
    tied score): ``AP = sum_k pos_k / P * TP_k / (TP_k + FP_k)`` with ``TP_k``, ``FP_k`` the counts in
    bins ``>= k``. Returns ``(...)`` float64; NaN where there is no positive (undefined).
    """
    pos = torch.flip(pos_hist.double(), [-1])
    neg = torch.flip(neg_hist.double(), [-1])
    tp = torch.cumsum(pos, -1)
    fp = torch.cumsum(neg, -1)
    denom = tp + fp
    precision = torch.where(denom > 0, tp / denom.clamp_min(1.0), torch.zeros_like(tp))
    num_pos = tp[..., -1:]
    d_recall = torch.where(num_pos > 0, pos / num_pos.clamp_min(1.0), torch.zeros_like(pos))
    ap = (d_recall * precision).sum(-1)
    return torch.where(num_pos[..., 0] > 0, ap, torch.full_like(ap, math.nan))


def logit_histograms(
    probs: Tensor,
    target: Tensor,
    num_bins: int,
    logit_max: float,
    valid_mask: Tensor | None = None,
    device: torch.device | None = None,
) -> Tensor:
    """Counts ``(2, T, num_bins)`` long of the pixels of ``probs (B, T, H, W)`` per (label, step,
    logit bin) (:func:`~pedpnp.metrics._checks.logit_bin_index`): ``[0]`` the pixels where
    ``target`` (0/1, same shape) is 0, ``[1]`` where it is 1; pixels where ``valid_mask``
    (broadcastable, optional) is False are left out. Inputs are checked by the caller. One
    ``bincount`` over ``label * T * nb + step * nb + bin`` (int32), on ``device`` (default: that
    of ``probs``)."""
    T, nb = int(probs.shape[1]), int(num_bins)
    dev = probs.device if device is None else device
    idx = logit_bin_index(probs.detach().to(dev), nb, logit_max)
    idx += (torch.arange(T, device=dev, dtype=torch.int32) * nb).view(1, T, 1, 1)
    idx.add_(target.detach().to(dev).to(torch.int32), alpha=T * nb)
    if valid_mask is not None:
        idx = idx[torch.broadcast_to(valid_mask.detach().to(dev).bool(), probs.shape)]
    return torch.bincount(idx.reshape(-1), minlength=2 * T * nb).view(2, T, nb)


class OccupancyAP(Metric):
    """Per-step scene-occupancy AP over every valid pixel of every frame.

    States are two ``(num_steps, num_bins)`` long histograms (``sum`` reduce) of positive and
    negative pixels, so memory is constant in the number of pixels. The bins are uniform in logit
    space (:func:`~pedpnp.metrics._checks.logit_bin_index`): bin ``k`` holds
    ``logit(p) = log(p / (1 - p))`` in ``[-L + k w, -L + (k + 1) w)`` with ``L = logit_max``
    (default 16) and ``w = 2 L / num_bins`` (0.0032 for the default 10000 bins); logits below
    ``-L`` (``p < 1.1e-7``, and ``p = 0``) go in the bottom bin, those from ``L - w`` up
    (``p > 1 - 1.1e-7``, and ``p = 1``) in the top one. AP per step is
    :func:`binned_average_precision`, scikit-learn's step-wise definition applied to the scores
    rounded down to their bin.

    Why logit bins: a confident model (a trained occupancy head: negatives' logits around -13 to
    -9, i.e. ``p`` of 2e-6 to 1e-4) puts nearly every pixel below 1e-4, where equal-width
    probability bins ``[k/n, (k+1)/n)`` lumped them all into the first bin and the AP came out
    2.5e-2 to 5e-2 low. A logit bin has constant relative width in ``p`` near 0 (``w``, 0.32 %) and
    in ``1 - p`` near 1, so the resolution follows the scores wherever they sit; near ``p = 1/2`` a
    bin is ``w / 4 = 8e-4`` wide, coarser than 1e-4 equal-width bins but still accurate (below). A
    hybrid (log-probability bins below some ``p``, linear above) would buy a little resolution in
    the middle at the cost of a second split parameter and a kinked grid; the logit grid already
    stays within 1e-3 everywhere tested. Clamping at ``+-L`` only ties pixels beyond
    ``1.1e-7`` / ``1 - 1.1e-7`` (a float32 sigmoid saturates to 1 above logit ~16.6 anyway); ties
    among negatives alone there cost nothing, as AP only evaluates precision at positives.

    Accuracy: ranking inside a bin is lost (its pixels become one tied threshold whose precision
    counts the whole bin), so where precision falls with the score the binned AP comes out low by
    about half the change of precision across one bin, ``~ w / 2 * E_pos |d precision / d logit|``;
    it scales with ``w``, so with fewer bins it grows (11 bins are off by several points). With the defaults, measured
    against scikit-learn's exact ``average_precision_score``: ``|error| <= 3e-4`` on confident
    outputs (negatives' logits U(-13, -9) or N(-11, 1), 1 % positives a few logits higher, or
    overlapping them heavily) and ``<= 5e-4`` on moderate ones (logits N(-1 + 1.5 y, 1), 20 k
    pixels a step); the tests assert ``< 1e-3``.

    ``compute()`` returns ``{"ap_per_step": (T,), "avg_map": mean over the steps with a
    positive, "final_map": last step}`` (float64; a step without positives has AP NaN, undefined
    and written as ``null``, not scikit-learn's 0, which would read as a useless forecast; no
    positive at any step: ``avg_map`` NaN too; all pixels positive gives 1). :meth:`curves` gives
    the PR and recall-vs-threshold curves. NaN or probabilities outside [0, 1] raise
    ``ValueError``, and so do targets other than 0/1 (or bool). Nothing updated: every AP is NaN.

    ``compute()`` also returns ``max_recall_per_step (T,)``, the share of the occupied pixels
    whose probability is at least ``recall_min_prob`` (counted exactly, in float64, not from the
    bins; NaN for a step without positives), and ``max_recall``, its mean over the steps with a
    positive: the most recall a map gives at a threshold that still means something. (Reading it
    at the lowest bin edge instead, ``p >= 1.1e-7``, gave a map with a constant 1e-4 floor recall
    1.)

    Args:
        num_steps: future steps ``T``.
        num_bins: histogram bins per step (``metrics.ap_bins``).
        logit_max: ``L``, the logit range ``[-L, L]`` the bins cover, in ``(0, 30]``.
        recall_min_prob: the probability a pixel needs to count towards ``max_recall``
            (``metrics.max_recall_min_prob``), in ``(0, 1]``.
    """

    is_differentiable = False
    higher_is_better = True
    full_state_update = False

    pos_hist: Tensor
    neg_hist: Tensor
    pos_above: Tensor

    def __init__(
        self,
        num_steps: int,
        num_bins: int = 10000,
        logit_max: float = 16.0,
        recall_min_prob: float = 0.01,
        **kwargs,
    ) -> None:
        super().__init__(**kwargs)
        if num_steps < 1 or num_bins < 1:
            raise ValueError("OccupancyAP: num_steps and num_bins must be positive")
        if not 0.0 < logit_max <= 30.0:  # beyond ~36 the top edges round to p = 1 in float64
            raise ValueError(f"OccupancyAP: logit_max must lie in (0, 30], got {logit_max}")
        if not 0.0 < float(recall_min_prob) <= 1.0:  # NaN fails too
            raise ValueError(
                f"OccupancyAP: recall_min_prob must lie in (0, 1], got {recall_min_prob}"
            )
        self.num_steps = int(num_steps)
        self.num_bins = int(num_bins)
        self.logit_max = float(logit_max)
        self.min_prob = float(recall_min_prob)
        shape = (self.num_steps, self.num_bins)
        self.add_state(
            "pos_hist", default=torch.zeros(shape, dtype=torch.long), dist_reduce_fx="sum"
        )
        self.add_state(
            "neg_hist", default=torch.zeros(shape, dtype=torch.long), dist_reduce_fx="sum"
        )
        self.add_state(
            "pos_above",
            default=torch.zeros(self.num_steps, dtype=torch.long),
            dist_reduce_fx="sum",
        )

    def update(self, probs: Tensor, target: Tensor, valid_mask: Tensor | None = None) -> None:
        """Add a batch.

        Args:
            probs: ``(B, T, H, W)`` occupancy probabilities in [0, 1].
            target: ``(B, T, H, W)`` occupancy, 0/1 (bool, integer or float) at every pixel, masked
                ones included; anything else raises ``ValueError``.
            valid_mask: optional bool mask broadcastable to ``probs`` (e.g. ``(B, 1, H, W)``);
                pixels where it is False are not counted.
        """
        if probs.ndim != 4 or probs.shape[1] != self.num_steps:
            raise ValueError(
                f"OccupancyAP: probs must be (B, {self.num_steps}, H, W), got {tuple(probs.shape)}"
            )
        if target.shape != probs.shape:
            raise ValueError(f"OccupancyAP: target {tuple(target.shape)} != {tuple(probs.shape)}")
        check_probabilities("OccupancyAP", probs)
        check_binary("OccupancyAP", target)
        dev = self.pos_hist.device
        hist = logit_histograms(probs, target, self.num_bins, self.logit_max, valid_mask, dev)
        self.neg_hist += hist[0]
        self.pos_hist += hist[1]
        # exact, not binned: positives at or above recall_min_prob (float64 comparison)
        above = target.detach().to(dev).bool() & (probs.detach().to(dev).double() >= self.min_prob)
        if valid_mask is not None:
            above &= torch.broadcast_to(valid_mask.detach().to(dev).bool(), probs.shape)
        self.pos_above += above.sum((0, 2, 3))

    def compute(self) -> dict[str, Tensor]:
        """``{"ap_per_step": (T,), "avg_map": (), "final_map": (), "max_recall_per_step": (T,),
        "max_recall": ()}`` (float64)."""
        ap = binned_average_precision(self.pos_hist, self.neg_hist)
        num_pos = self.pos_hist.sum(-1)
        recall = torch.where(
            num_pos > 0,
            self.pos_above.double() / num_pos.clamp_min(1).double(),
            torch.full_like(ap, math.nan),
        )
        return {
            "ap_per_step": ap,
            "avg_map": ap.nanmean(),
            "final_map": ap[-1],
            "max_recall_per_step": recall,
            "max_recall": recall.nanmean(),
        }

    def curves(self) -> dict[str, Tensor]:
        """Precision-recall and recall-vs-threshold curves per step, from the histograms.

        Returns float64 ``thresholds (nb,)``: the bins' lower edges in probability space,
        ascending (:func:`~pedpnp.metrics._checks.logit_bin_edges`: ``thresholds[0] = 0``, which
        predicts everything, and ``thresholds[k] ~ sigmoid(-L + k w)``, so ``thresholds[1]`` is
        the lowest threshold above the bottom bin, ~1.13e-7 with the defaults, and
        ``thresholds[-1] ~ 1 - 1.13e-7``); a pixel is predicted positive at ``thresholds[k]``
        exactly when its probability is at least that. Also ``precision (T, nb)``,
        ``recall (T, nb)`` (NaN for a step without positives), ``num_pos (T,)`` and
        ``num_neg (T,)``. Precision is 1 where nothing is predicted positive (the curve's left
        end, as scikit-learn does).
        """
        pos, neg = self.pos_hist.double(), self.neg_hist.double()
        tp = torch.flip(torch.cumsum(torch.flip(pos, [-1]), -1), [-1])  # pixels with bin >= k
        fp = torch.flip(torch.cumsum(torch.flip(neg, [-1]), -1), [-1])
        num_pos, num_neg = pos.sum(-1), neg.sum(-1)
        denom = tp + fp
        precision = torch.where(denom > 0, tp / denom.clamp_min(1.0), torch.ones_like(tp))
        nan = torch.full_like(tp, float("nan"))
        recall = torch.where(num_pos[:, None] > 0, tp / num_pos[:, None].clamp_min(1.0), nan)
        return {
            "thresholds": logit_bin_edges(self.num_bins, self.logit_max, device=pos.device),
            "precision": precision,
            "recall": recall,
            "num_pos": num_pos,
            "num_neg": num_neg,
        }
