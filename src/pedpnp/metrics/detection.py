"""Detection average precision at centre-distance thresholds."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor
from torchmetrics import Metric
from torchmetrics.utilities import dim_zero_cat

from pedpnp.metrics._checks import check_finite
from pedpnp.metrics.matching import greedy_match


def interpolated_average_precision(scores: Tensor, tp: Tensor, num_gt: int | Tensor) -> Tensor:
    """All-point interpolated AP of ranked detections.

    Args:
        scores: ``(N,)`` detection confidences.
        tp: ``(N,)`` 1 for a true positive, 0 for a false positive.
        num_gt: number of (non-ignored) ground truths; recall is ``TP / num_gt``.

    Returns:
        Scalar float64 tensor. The PR curve has one point per distinct score (detections with equal
        scores enter together, as in scikit-learn); precision is replaced by its monotone envelope
        ``p_interp(r) = max_{r' >= r} p(r')`` and ``AP = sum_k (r_k - r_{k-1}) p_interp(r_k)`` with
        ``r_0 = 0``. NaN when ``num_gt == 0`` (undefined: no positive to find, written as
        ``null``), 0 when there are positives but no detections.
    """
    num_gt = int(num_gt)
    if num_gt == 0:
        return torch.full((), math.nan, dtype=torch.float64)
    if scores.numel() == 0:
        return torch.zeros((), dtype=torch.float64)
    scores = scores.detach().double().reshape(-1)
    tp = tp.detach().double().reshape(-1)
    order = torch.argsort(scores, descending=True, stable=True)
    s, t = scores[order], tp[order]
    tp_cum = torch.cumsum(t, 0)
    fp_cum = torch.cumsum(1.0 - t, 0)
    last = torch.tensor([s.numel() - 1], device=s.device)
    ends = torch.cat([torch.nonzero(s[1:] != s[:-1]).reshape(-1), last])  # end of each tie group
    tpc, fpc = tp_cum[ends], fp_cum[ends]
    precision = tpc / (tpc + fpc)
    envelope = torch.flip(torch.cummax(torch.flip(precision, [0]), 0).values, [0])
    d_tp = tpc - torch.cat([tpc.new_zeros(1), tpc[:-1]])  # recall step x num_gt, an integer
    return (d_tp * envelope).sum() / num_gt


class DetectionAP(Metric):
    """Average precision of centre-point detections, one value per distance threshold.

    Matching (inside :meth:`update`, so frame indices only need to be unique within one call):
    :func:`~pedpnp.metrics.matching.greedy_match` per threshold, detections in descending score
    order, each taking the nearest untaken truth of its frame with centre distance ``< t`` metres.

    Ignored truths (``gt_ignore``, e.g. pedestrians without LiDAR points) count neither as positives
    nor negatives, COCO-style: detections are first matched against the non-ignored truths only;
    the detections left unmatched are then matched (same greedy rule, one detection per ignored
    truth) against the ignored truths, and those that find one are dropped from the ranking instead
    of counting as false positives. Hence ignoring a truth can only remove false positives relative
    to deleting it.

    AP (:func:`interpolated_average_precision`): the area under the precision-recall curve over all
    detections of all updates, with precision made monotone (all-point interpolation, VOC 2010+ /
    COCO without the 101-point recall sampling); recall is relative to all non-ignored truths, so
    truths never matched cap the reachable recall. NaN when there is no non-ignored truth.

    ``compute()`` returns ``{f"ap@{t:g}": scalar tensor}``, e.g. ``{"ap@0.5": ...}``. Edge
    cases: no (non-ignored) truth or nothing updated -> NaN (undefined, never 0, which would
    read as a detector that finds nothing); truths but no detection -> 0; any score
    works (0 and 1 included; only the order matters); NaN / inf coordinates or scores raise
    ``ValueError``.
    """

    is_differentiable = False
    higher_is_better = True
    full_state_update = False

    scores: list[Tensor]
    tp: list[Tensor]
    dropped: list[Tensor]
    num_gt: Tensor

    def __init__(self, thresholds: Sequence[float] = (0.5,), **kwargs) -> None:
        super().__init__(**kwargs)
        if len(thresholds) == 0:
            raise ValueError("DetectionAP needs at least one threshold")
        self.thresholds = tuple(float(t) for t in thresholds)
        self.add_state("scores", default=[], dist_reduce_fx="cat")
        # (D, K) per-threshold flags stored flat (D * K,) in float: 1-D states of the metric dtype
        # are what torchmetrics pads/gathers for ranks with uneven or no data.
        self.add_state("tp", default=[], dist_reduce_fx="cat")
        self.add_state("dropped", default=[], dist_reduce_fx="cat")
        self.add_state("num_gt", default=torch.zeros((), dtype=torch.long), dist_reduce_fx="sum")

    def update(
        self,
        pred_xy: Tensor,
        pred_scores: Tensor,
        pred_batch: Tensor,
        gt_xy: Tensor,
        gt_batch: Tensor,
        gt_ignore: Tensor | None = None,
    ) -> None:
        """Add one batch.

        Args:
            pred_xy: ``(D, 2)`` detection centres; pred_scores ``(D,)``; pred_batch ``(D,)`` frame
                index local to this batch.
            gt_xy: ``(G, 2)`` truth centres; gt_batch ``(G,)`` frame index local to this batch.
            gt_ignore: optional ``(G,)`` bool, truths that are neither positives nor negatives.
        """
        D, G, K = int(pred_xy.shape[0]), int(gt_xy.shape[0]), len(self.thresholds)
        for name, x in (("pred_xy", pred_xy), ("pred_scores", pred_scores), ("gt_xy", gt_xy)):
            check_finite(f"DetectionAP {name}", x)
        if gt_ignore is None:
            gt_ignore = torch.zeros(G, dtype=torch.bool, device=gt_xy.device)
        gt_ignore = gt_ignore.reshape(G).bool()
        keep = ~gt_ignore
        tp = torch.zeros(D, K, dtype=torch.bool)
        dropped = torch.zeros(D, K, dtype=torch.bool)
        for k, t in enumerate(self.thresholds):
            m = greedy_match(pred_xy, pred_scores, pred_batch, gt_xy[keep], gt_batch[keep], t)
            tp[:, k] = m.cpu() >= 0
            if bool(gt_ignore.any()):
                rest = ~tp[:, k]
                rest_dev = rest.to(pred_xy.device)
                m2 = greedy_match(
                    pred_xy[rest_dev],
                    pred_scores[rest_dev],
                    pred_batch[rest_dev],
                    gt_xy[gt_ignore],
                    gt_batch[gt_ignore],
                    t,
                )
                dropped[rest, k] = m2.cpu() >= 0
        dev = self.num_gt.device
        self.scores.append(pred_scores.detach().reshape(D).float().to(dev))
        self.tp.append(tp.float().reshape(-1).to(dev))
        self.dropped.append(dropped.float().reshape(-1).to(dev))
        self.num_gt += keep.sum().to(dev)

    def compute(self) -> dict[str, Tensor]:
        """``{f"ap@{t:g}": AP}`` per threshold (float64 scalars)."""
        K = len(self.thresholds)
        dev = self.num_gt.device
        if isinstance(self.scores, list) and len(self.scores) == 0:
            scores = torch.zeros(0, device=dev)
            tp = dropped = torch.zeros(0, K, device=dev)
        else:
            scores = dim_zero_cat(self.scores)
            tp = dim_zero_cat(self.tp).reshape(-1, K)
            dropped = dim_zero_cat(self.dropped).reshape(-1, K)
        out = {}
        for k, t in enumerate(self.thresholds):
            kept = dropped[:, k] < 0.5
            ap = interpolated_average_precision(scores[kept], tp[kept, k], self.num_gt)
            out[f"ap@{t:g}"] = ap.to(dev)
        return out
