"""Missed coverage: how much occupancy a scene map puts on the pedestrians the detector missed."""

from __future__ import annotations

import math

import torch
from torch import Tensor
from torchmetrics import Metric

from pedpnp.core.geometry import BEVGrid
from pedpnp.metrics._checks import check_finite, check_probabilities


def check_missed_inputs(
    name: str,
    num_steps: int,
    scene_grid: BEVGrid,
    probs: Tensor,
    points: Tensor,
    valid: Tensor,
    point_batch: Tensor,
) -> None:
    """Raise ``ValueError`` (prefixed ``name``) unless ``probs`` is ``(B, T, H, W)`` on
    ``scene_grid`` in ``[0, 1]``, ``points`` ``(M, T, 2)`` finite where ``valid`` (bool ``(M, T)``)
    is True, and ``point_batch`` integer ``(M,)`` in ``[0, B)``: the missed pedestrians' inputs of
    :class:`MissedCoverage` and of the metrics of :mod:`pedpnp.metrics.missed`."""
    T, (H, W) = num_steps, scene_grid.shape
    if probs.ndim != 4 or tuple(probs.shape[1:]) != (T, H, W):
        raise ValueError(f"{name}: probs must be (B, {T}, {H}, {W}), got {tuple(probs.shape)}")
    M = int(points.shape[0]) if points.ndim else -1
    if points.ndim != 3 or tuple(points.shape[1:]) != (T, 2):
        raise ValueError(f"{name}: points must be (M, {T}, 2), got {tuple(points.shape)}")
    if tuple(valid.shape) != (M, T) or valid.dtype != torch.bool:
        raise ValueError(
            f"{name}: valid must be bool ({M}, {T}), got {valid.dtype} {tuple(valid.shape)}"
        )
    check_frame_index(f"{name}: point_batch", point_batch, M, probs.shape[0])
    check_probabilities(f"{name} probs", probs)
    check_finite(f"{name} points", points[valid.to(points.device)])


def check_frame_index(name: str, index: Tensor, length: int, num_frames: int) -> None:
    """Raise ``ValueError`` (prefixed ``name``) unless ``index`` is an integer ``(length,)``
    tensor with values in ``[0, num_frames)``."""
    if (
        tuple(index.shape) != (length,)
        or index.dtype.is_floating_point
        or index.dtype.is_complex
        or index.dtype == torch.bool
    ):
        raise ValueError(
            f"{name} must be integer ({length},), got {index.dtype} {tuple(index.shape)}"
        )
    if length:
        lo, hi = torch.aminmax(index)
        if int(lo) < 0 or int(hi) >= num_frames:
            raise ValueError(f"{name} must lie in [0, {num_frames}), got [{int(lo)}, {int(hi)}]")


def counted_cells(grid: BEVGrid, points: Tensor, valid: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """The counted (pedestrian, step) pairs of ``points (M, T, 2)``, ``valid (M, T)`` and their
    cells: ``counted (M, T)`` bool (valid and on ``grid``), ``rows``, ``cols`` ``(M, T)`` long
    (clamped onto the grid; read only where counted), on ``valid``'s device.

    The cell is that of the real coordinates (float64: float32 would round a point a hair below a
    cell edge up into the next cell); invalid steps are zeroed, never read."""
    H, W = grid.shape
    dev = valid.device
    xy = torch.where(valid[..., None], points.detach().to(dev, torch.float64), 0.0)
    counted = valid & grid.contains(xy)
    rc = grid.pixel_index(xy)
    return counted, rc[..., 0].clamp(0, H - 1), rc[..., 1].clamp(0, W - 1)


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
        check_missed_inputs("MissedCoverage", self.num_steps, self.scene_grid, probs, points,
                            valid, point_batch)  # fmt: skip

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
        T = self.num_steps
        dev = probs.device
        valid = valid.to(dev)
        counted, rows, cols = counted_cells(self.scene_grid, points, valid)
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
