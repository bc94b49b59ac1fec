"""The detector's operating point: the score at which detection recall reaches the common recall.

The paper evaluates every model at a common detection recall (70 %): detections below "the detection
threshold given by the desired common recall" are dropped after NMS, and what remains feeds the
prediction head, P_agg and every downstream metric. :class:`OperatingPoint` finds that threshold
over a whole split (validation, in :class:`~pedpnp.training.module.PnPModule`) and reports the recall and
precision that a given threshold reaches (on test).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor
from torchmetrics import Metric

from pedpnp.metrics._checks import cat_state, check_finite
from pedpnp.metrics.motion import recall_threshold


class OperatingPoint(Metric):
    """Detection scores and true-positive flags over a split, for the recall-point threshold.

    States (``cat`` / ``sum``, DDP-reducible): every detection's score and whether it is a true
    positive (matched to a positive truth, each truth at most once), and ``num_gt``, the positive
    truths (e.g. pedestrians with LiDAR points).

    ``compute()`` returns float64 ``threshold``: the largest score at which recall reaches
    ``recall`` (:func:`~pedpnp.metrics.motion.recall_threshold`; NaN when it is never reached or
    there is no truth), and ``max_recall``, the recall of every detection kept. :meth:`at` gives
    the recall and precision of the detections scoring at least a given threshold.
    """

    is_differentiable = False
    higher_is_better = None
    full_state_update = False

    def __init__(self, recall: float = 0.7, **kwargs) -> None:
        super().__init__(**kwargs)
        if not 0.0 < recall <= 1.0:
            raise ValueError(f"OperatingPoint: recall must lie in (0, 1], got {recall}")
        self.recall = float(recall)
        self.add_state("score", default=[], dist_reduce_fx="cat")
        self.add_state("tp", default=[], dist_reduce_fx="cat")
        self.add_state("num_gt", default=torch.zeros((), dtype=torch.long), dist_reduce_fx="sum")

    def update(self, scores: Tensor, tp: Tensor, num_gt: int | Tensor) -> None:
        """``scores (D,)``, ``tp (D,)`` bool (true positive), ``num_gt`` positives of the batch."""
        if scores.shape != tp.shape or scores.ndim != 1:
            raise ValueError(
                f"OperatingPoint: scores {tuple(scores.shape)} and tp {tuple(tp.shape)} must be "
                "equal 1-D shapes"
            )
        check_finite("OperatingPoint scores", scores)
        dev = self.num_gt.device
        self.score.append(scores.detach().float().to(dev))
        self.tp.append(tp.detach().bool().float().to(dev))
        self.num_gt += int(num_gt)

    def _cat(self, name: str) -> Tensor:
        return cat_state(getattr(self, name), self.num_gt.device)

    def compute(self) -> dict[str, Tensor]:
        """``{"threshold", "max_recall"}`` (float64); see the class docstring."""
        score, tp = self._cat("score").double(), self._cat("tp").bool()
        n = int(self.num_gt)
        tau = recall_threshold(score[tp], n, self.recall)
        max_recall = int(tp.sum()) / n if n else math.nan
        f64 = {"dtype": torch.float64}
        return {
            "threshold": torch.tensor(tau, **f64),
            "max_recall": torch.tensor(max_recall, **f64),
        }

    def at(self, threshold: float) -> dict[str, float]:
        """Recall and precision of the detections with ``score >= threshold`` (NaN: undefined)."""
        with self.sync_context():  # a no-op without a process group
            score, tp = self._cat("score").double(), self._cat("tp").bool()
            n = int(self.num_gt)
        kept = score >= threshold
        n_kept, n_tp = int(kept.sum()), int((kept & tp).sum())
        return {
            "recall": n_tp / n if n else math.nan,
            "precision": n_tp / n_kept if n_kept else math.nan,
            "detections": float(n_kept),
        }
