"""Missed coverage: how much occupancy a scene map puts on the pedestrians the detector missed."""

from __future__ import annotations

import math

import torch
from torch import Tensor
from torchmetrics import Metric

from pedpnp.core.geometry import BEVGrid
from pedpnp.metrics._checks import check_finite, check_probabilities


class MissedCoverage(Metric):
    """Scene-map occupancy probability at missed pedestrians' true future positions, per step.

    The scene occupancy head is meant to cover the pedestrians the detector missed at its operating
    point. For every missed pedestrian (the caller decides who) and every valid future step, this
    reads the probability a scene map ``probs`` puts on **the cell containing the true centre**
    (:meth:`BEVGrid.pixel_index`; a 0.6 m pedestrian covers about one 1 m scene cell). One metric
    instance per map: the scene node's output, or ``P_agg`` (the aggregation of the per-actor
    forecasts). A (pedestrian, step) pair is *counted* when the step is valid and the true centre
    lies on ``scene_grid`` (:meth:`BEVGrid.contains`); valid pairs off the grid are not counted
    but tallied in ``outside``. Higher is better.

    Args:
        num_steps: ``T``, the number of future steps.
        scene_grid: the grid the maps live on (``(H, W) = scene_grid.shape``).
        threshold: a counted pair is a *hit* when its cell probability is ``>= threshold``
            (compared in float64), in ``[0, 1]``.

    States (all ``sum`` reduce, constant memory): ``prob_sum (T,)`` float64, ``hit (T,)`` long,
    ``count (T,)`` long (counted pairs), ``outside (T,)`` long (valid pairs off the grid) and
    ``num_missed`` () long (missed pedestrians with at least one counted step).

    ``compute()`` returns float64 scalars unless noted: ``mean_prob`` (mean over all counted
    pairs), ``mean_prob_final`` (last step), ``mean_prob_per_step (T,)``, ``recall`` (share of
    counted pairs with probability ``>= threshold``), ``recall_final``, ``recall_per_step (T,)``,
    ``count`` (counted pairs), ``num_missed``, ``outside`` (valid pairs off the grid). A mean or
    share over no pair is NaN (never 0, which would read as "covered nothing"); the counts are
    then 0.
    """

    is_differentiable = False
    higher_is_better = True
    full_state_update = False

    prob_sum: Tensor
    hit: Tensor
    count: Tensor
    outside: Tensor
    num_missed: Tensor

    def __init__(
        self, num_steps: int, scene_grid: BEVGrid, threshold: float = 0.5, **kwargs
    ) -> None:
        super().__init__(**kwargs)
        if num_steps < 1:
            raise ValueError(f"MissedCoverage: num_steps must be positive, got {num_steps}")
        if not 0.0 <= float(threshold) <= 1.0:  # NaN fails too
            raise ValueError(f"MissedCoverage: threshold must lie in [0, 1], got {threshold}")
        self.num_steps, self.scene_grid, self.threshold = (
            int(num_steps),
            scene_grid,
            float(threshold),
        )
        T = self.num_steps
        self.add_state("prob_sum", torch.zeros(T, dtype=torch.float64), dist_reduce_fx="sum")
        for name in ("hit", "count", "outside"):
            self.add_state(name, torch.zeros(T, dtype=torch.long), dist_reduce_fx="sum")
        self.add_state("num_missed", torch.zeros((), dtype=torch.long), dist_reduce_fx="sum")

    def _check(self, probs: Tensor, points: Tensor, valid: Tensor, point_batch: Tensor) -> None:
        T, (H, W) = self.num_steps, self.scene_grid.shape
        if probs.ndim != 4 or tuple(probs.shape[1:]) != (T, H, W):
            raise ValueError(
                f"MissedCoverage: probs must be (B, {T}, {H}, {W}), got {tuple(probs.shape)}"
            )
        M = int(points.shape[0]) if points.ndim else -1
        if points.ndim != 3 or tuple(points.shape[1:]) != (T, 2):
            raise ValueError(
                f"MissedCoverage: points must be (M, {T}, 2), got {tuple(points.shape)}"
            )
        if tuple(valid.shape) != (M, T) or valid.dtype != torch.bool:
            raise ValueError(
                f"MissedCoverage: valid must be bool ({M}, {T}), got {valid.dtype} {tuple(valid.shape)}"
            )
        if (
            tuple(point_batch.shape) != (M,)
            or point_batch.dtype.is_floating_point
            or point_batch.dtype.is_complex
            or point_batch.dtype == torch.bool
        ):
            raise ValueError(
                f"MissedCoverage: point_batch must be integer ({M},), got "
                f"{point_batch.dtype} {tuple(point_batch.shape)}"
            )
        if M:
            lo, hi = torch.aminmax(point_batch)
            if int(lo) < 0 or int(hi) >= probs.shape[0]:
                raise ValueError(
                    f"MissedCoverage: point_batch must lie in [0, {probs.shape[0]}), "
                    f"got [{int(lo)}, {int(hi)}]"
                )
        check_probabilities("MissedCoverage probs", probs)
        check_finite("MissedCoverage points", points[valid.to(points.device)])

    def update(self, probs: Tensor, points: Tensor, valid: Tensor, point_batch: Tensor) -> None:
        """Add one batch.

        Args:
            probs: ``(B, T, H, W)`` occupancy probabilities in ``[0, 1]`` on ``scene_grid``.
            points: ``(M, T, 2)`` ego-frame future positions ``(x, y)`` (metres) of the ``M``
                missed pedestrians; entries where ``valid`` is False are never read (NaN is fine).
            valid: ``(M, T)`` bool, the step has a labelled position.
            point_batch: ``(M,)`` integer frame of each pedestrian, in ``[0, B)``.

        One batched gather of the ``M * T`` cells. Raises ``ValueError`` on a wrong shape or
        dtype, a frame index out of range, probabilities outside ``[0, 1]`` (or NaN), or a
        non-finite valid point.
        """
        self._check(probs, points, valid, point_batch)
        T, (H, W) = self.num_steps, self.scene_grid.shape
        dev = probs.device
        valid = valid.to(dev)
        # float64 so a point's cell is that of its real coordinates; invalid steps zeroed, not read
        xy = torch.where(valid[..., None], points.detach().to(dev, torch.float64), 0.0)
        counted = valid & self.scene_grid.contains(xy)
        rc = self.scene_grid.pixel_index(xy)
        rows, cols = rc[..., 0].clamp(0, H - 1), rc[..., 1].clamp(0, W - 1)
        frames = point_batch.to(dev).long()[:, None].expand(-1, T)
        steps = torch.arange(T, device=dev)[None, :].expand(rows.shape[0], -1)
        p = probs.detach()[frames, steps, rows, cols].double()  # (M, T), one gather
        p = torch.where(counted, p, 0.0)
        hit = counted & (p >= self.threshold)
        sdev = self.prob_sum.device
        self.prob_sum += p.sum(0).to(sdev)
        self.hit += hit.sum(0).to(sdev)
        self.count += counted.sum(0).to(sdev)
        self.outside += (valid & ~counted).sum(0).to(sdev)
        self.num_missed += counted.any(1).sum().to(sdev)

    def compute(self) -> dict[str, Tensor]:
        """See the class docstring; float64 values, NaN means where nothing was counted."""
        n = self.count
        nan = torch.full_like(self.prob_sum, math.nan)
        per_step = torch.where(n > 0, self.prob_sum / n.clamp_min(1), nan)
        recall_step = torch.where(n > 0, self.hit.double() / n.clamp_min(1), nan)
        total = n.sum()
        if total > 0:
            mean, recall = self.prob_sum.sum() / total, self.hit.sum().double() / total
        else:
            mean, recall = nan[0].clone(), nan[0].clone()
        return {
            "mean_prob": mean,
            "mean_prob_final": per_step[-1],
            "mean_prob_per_step": per_step,
            "recall": recall,
            "recall_final": recall_step[-1],
            "recall_per_step": recall_step,
            "count": total.double(),
            "num_missed": self.num_missed.double(),
            "outside": self.outside.sum().double(),
        }
