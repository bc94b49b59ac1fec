"""The four loss terms of the paper (appendix, "Loss and Training Details").

``L = λ1 L_class + λ2 L_reg + λ3 L_pred + λ4 L_scene``. Normalisation (the paper writes plain sums,
which make the loss scale grow with the number of actors and pixels): ``L_class`` and ``L_scene``
are divided by the number of selected samples, ``L_reg`` by the number of positive anchors,
``L_pred`` by the number of (actor, step) targets on the grid.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor


def hard_negative_mask(
    loss: Tensor, labels: Tensor, ratio: float = 3.0, min_negatives: int = 16
) -> Tensor:
    """Select all positives and the ``ratio x #positives`` highest-loss negatives per row.

    ``loss``, ``labels`` ``(R, P)``: one row per frame (or frame and step); labels 1 positive, 0
    negative, -1 ignored. Rows without positives keep ``min_negatives`` negatives, so a frame with no
    pedestrians still teaches the detector to stay quiet. Returns a boolean ``(R, P)`` mask.
    """
    pos = labels == 1
    neg = labels == 0
    k = (pos.sum(1) * ratio).long().clamp_min(min_negatives)  # (R,)
    neg_loss = torch.where(neg, loss.detach(), torch.full_like(loss, -1.0))
    order = neg_loss.argsort(1, descending=True)
    rank = torch.empty_like(order)
    rank.scatter_(1, order, torch.arange(loss.shape[1], device=loss.device).expand_as(order))
    chosen = neg & (rank < k[:, None])
    return pos | chosen


def detection_class_loss(
    logits: Tensor, labels: Tensor, ratio: float = 3.0, min_negatives: int = 16
) -> Tensor:
    """BCE over positives and mined hard negatives. ``logits``, ``labels`` ``(B, H, W)``."""
    b = logits.shape[0]
    flat_logits, flat_labels = logits.reshape(b, -1), labels.reshape(b, -1)
    bce = F.binary_cross_entropy_with_logits(
        flat_logits, flat_labels.clamp_min(0), reduction="none"
    )
    mask = hard_negative_mask(bce, flat_labels, ratio, min_negatives)
    return (bce * mask).sum() / mask.sum().clamp_min(1)


def detection_reg_loss(offsets: Tensor, targets: Tensor, labels: Tensor) -> Tensor:
    """Smooth L1 on ``(dx, dy, sin, cos)`` at positive anchors. ``offsets``, ``targets``
    ``(B, 4, H, W)``; ``labels (B, H, W)``."""
    pos = (labels == 1)[:, None].expand_as(offsets)
    if not pos.any():
        return offsets.sum() * 0.0
    per = F.smooth_l1_loss(offsets[pos], targets[pos], reduction="sum", beta=1.0)
    return per / (labels == 1).sum()


def motion_nll_loss(nll: Tensor, weight: Tensor) -> Tensor:
    """Mean of per-(actor, step) NLL ``(N, T)`` over the targets selected by ``weight (N, T)``."""
    w = weight.float()
    return (nll * w).sum() / w.sum().clamp_min(1)


def scene_occupancy_loss(
    probs: Tensor,
    target: Tensor,
    ratio: float = 3.0,
    min_negatives: int = 16,
    eps: float = 1e-6,
) -> Tensor:
    """Per-pixel BCE with hard-negative mining per frame and step.

    ``probs``, ``target`` ``(B, T, H, W)``; ``probs`` are probabilities (P_agg has no logits).
    """
    b, t = probs.shape[:2]
    p = probs.reshape(b * t, -1).clamp(eps, 1 - eps)
    y = target.reshape(b * t, -1).float()
    bce = F.binary_cross_entropy(p, y, reduction="none")
    mask = hard_negative_mask(bce, y, ratio, min_negatives)
    return (bce * mask).sum() / mask.sum().clamp_min(1)


@dataclass(frozen=True)
class LossWeights:
    """λ1..λ4 of the paper (defaults: 1, 1, 1, 0.5)."""

    class_: float = 1.0
    reg: float = 1.0
    pred: float = 1.0
    scene: float = 0.5

    def __post_init__(self) -> None:
        for name in ("class_", "reg", "pred", "scene"):
            if getattr(self, name) < 0:
                raise ValueError(f"loss weight {name} must be >= 0, got {getattr(self, name)}")

    def total(self, terms: dict[str, Tensor]) -> Tensor:
        """Weighted sum of ``terms`` with keys ``class``, ``reg``, ``pred``, ``scene``."""
        return (
            self.class_ * terms["class"]
            + self.reg * terms["reg"]
            + self.pred * terms["pred"]
            + self.scene * terms["scene"]
        )
