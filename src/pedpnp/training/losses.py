"""The four loss terms of the paper (appendix, "Loss and Training Details").

``L = λ1 L_class + λ2 L_reg + λ3 L_pred + λ4 L_scene``. ``reduction`` (``loss.reduction``) says how
each term is normalised:

* ``sum`` (the paper's plain sums, on which its λ were cross-validated): each term is the sum over
  its selected samples, divided by the number of frames in the batch only (so the loss does not
  depend on the batch size). ``L_pred`` and ``L_scene`` then outweigh ``L_class`` and ``L_reg`` in
  proportion to their sample counts, as in the paper.
* ``mean``: ``L_class`` and ``L_scene`` are divided by the number of selected samples, ``L_reg`` by
  the number of positive anchors, ``L_pred`` by the number of (actor, step) targets on the grid;
  every term is O(1) and the λ weight equally-scaled terms.

Off-grid motion targets (a future position outside the actor grid, common when the horizon
outruns the grid: data=ucy at scale=cpu) are not dropped from ``L_pred`` for a grid head: the
categorical NLL is taken at the *border cell* where the segment from the actor to the target
leaves the grid (:func:`grid_border_future`), so the head learns to push mass outward in the
right direction instead of never seeing its fastest walkers. The metrics score an off-grid truth
on the same cell (:func:`pedpnp.metrics.motion.onto_grid`). Density and sample heads (Gaussian,
KDE) keep the true target: their loss is defined off the grid.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from pedpnp.core.geometry import BEVGrid, se2_matrix, transform_points, world_to_actor
from pedpnp.metrics.motion import onto_grid

REDUCTIONS = ("sum", "mean")


def _reduce(total: Tensor, count: Tensor | int, num_frames: int, reduction: str) -> Tensor:
    """``total / count`` (``mean``) or ``total / num_frames`` (``sum``); see the module docstring."""
    if reduction == "sum":
        return total / max(int(num_frames), 1)
    if reduction == "mean":
        return total / (count.clamp_min(1) if isinstance(count, Tensor) else max(count, 1))
    raise ValueError(f"loss.reduction = {reduction!r}: allowed: {', '.join(REDUCTIONS)}")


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
    logits: Tensor,
    labels: Tensor,
    ratio: float = 3.0,
    min_negatives: int = 16,
    reduction: str = "mean",
) -> Tensor:
    """BCE over positives and mined hard negatives. ``logits``, ``labels`` ``(B, H, W)``."""
    b = logits.shape[0]
    flat_logits, flat_labels = logits.reshape(b, -1), labels.reshape(b, -1)
    bce = F.binary_cross_entropy_with_logits(
        flat_logits, flat_labels.clamp_min(0), reduction="none"
    )
    mask = hard_negative_mask(bce, flat_labels, ratio, min_negatives)
    return _reduce((bce * mask).sum(), mask.sum(), b, reduction)


def detection_reg_loss(
    offsets: Tensor, targets: Tensor, labels: Tensor, reduction: str = "mean"
) -> Tensor:
    """Smooth L1 on ``(dx, dy, sin, cos)`` at positive anchors. ``offsets``, ``targets``
    ``(B, 4, H, W)``; ``labels (B, H, W)``."""
    pos = (labels == 1)[:, None].expand_as(offsets)
    if not pos.any():
        return offsets.sum() * 0.0
    per = F.smooth_l1_loss(offsets[pos], targets[pos], reduction="sum", beta=1.0)
    return _reduce(per, (labels == 1).sum(), offsets.shape[0], reduction)


def motion_nll_loss(
    nll: Tensor, weight: Tensor, num_frames: int = 1, reduction: str = "mean"
) -> Tensor:
    """Per-(actor, step) NLL ``(N, T)`` over the targets selected by ``weight (N, T)``: their mean,
    or (``sum``) their sum over the batch's ``num_frames`` frames."""
    w = weight.float()
    return _reduce((nll * w).sum(), w.sum(), num_frames, reduction)


def grid_border_future(future: Tensor, poses: Tensor, actor_grid: BEVGrid) -> tuple[Tensor, Tensor]:
    """Ego-frame ``future (N, T, 2)`` of actors at ``poses (N, 3)`` with every off-grid target
    moved onto the border cell of ``actor_grid`` along the ray from the actor (on-grid targets
    and NaN unchanged): the categorical-NLL target of a grid head. Returns ``(future', off (N, T))``
    where ``off`` marks the moved (finite, off-grid) targets."""
    local = world_to_actor(poses, future)
    off = torch.isfinite(local).all(-1) & ~actor_grid.contains(local)
    moved = transform_points(se2_matrix(poses), onto_grid(local, actor_grid))
    return torch.where(off[..., None], moved, future), off


def scene_occupancy_loss(
    probs: Tensor,
    target: Tensor,
    ratio: float = 3.0,
    min_negatives: int = 16,
    eps: float = 1e-6,
    reduction: str = "mean",
) -> Tensor:
    """Per-pixel BCE with hard-negative mining per frame and step.

    ``probs``, ``target`` ``(B, T, H, W)``; ``probs`` are probabilities (P_agg has no logits).
    """
    b, t = probs.shape[:2]
    p = probs.reshape(b * t, -1).clamp(eps, 1 - eps)
    y = target.reshape(b * t, -1).float()
    bce = F.binary_cross_entropy(p, y, reduction="none")
    mask = hard_negative_mask(bce, y, ratio, min_negatives)
    return _reduce((bce * mask).sum(), mask.sum(), b, reduction)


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
