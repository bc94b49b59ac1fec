"""Undetected-occupancy: how much probability detected actors' forecasts put on missed pedestrians."""

from __future__ import annotations

import math

import torch
from torch import Tensor
from torchmetrics import Metric

from pedpnp.core.geometry import BEVGrid, world_to_actor
from pedpnp.metrics._checks import check_finite, check_probabilities


def forecast_probability_at(
    pmf: Tensor,
    poses: Tensor,
    batch_idx: Tensor,
    points: Tensor,
    point_batch: Tensor,
    actor_grid: BEVGrid,
) -> Tensor:
    """``P(x) = 1 - prod_n (1 - p_n(x))`` of the actors of each point's frame, at every point.

    Args:
        pmf: ``(D, T, h, w)`` actor forecasts over ``actor_grid`` in each actor's frame.
        poses: ``(D, 3)`` actor poses ``(x, y, heading)`` in the ego frame; batch_idx ``(D,)``.
        points: ``(M, T, 2)`` ego-frame positions, one per step; point_batch ``(M,)`` their frame.

    Returns ``(M, T)`` float64: ``p_n(x)`` is actor ``n``'s probability of the actor-grid cell
    containing ``x`` at that step (0 when ``x`` is off its grid), combined over the actors of the
    same frame as the scene aggregation ``P_agg`` does. 0 where a frame has no actor. Batched over
    all (actor, point) pairs of equal frame.
    """
    D, T, h, w = pmf.shape
    M = int(points.shape[0])
    out = torch.zeros(M, T, dtype=torch.float64, device=points.device)
    if D == 0 or M == 0:
        return out
    pair = batch_idx.reshape(D, 1) == point_batch.reshape(1, M)
    di, mi = torch.nonzero(pair, as_tuple=True)  # (E,)
    if di.numel() == 0:
        return out
    local = world_to_actor(poses[di].double(), points[mi].double())  # (E, T, 2)
    inside = actor_grid.contains(local)
    rc = actor_grid.pixel_index(local)
    flat = (rc[..., 0].clamp(0, h - 1) * w + rc[..., 1].clamp(0, w - 1)).long()
    # one gather of E*T cells from the flat pmf (not a (E, T, h*w) copy of each pair's pmf)
    step = torch.arange(T, device=flat.device)
    p = pmf.detach().reshape(-1)[(di[:, None] * T + step) * (h * w) + flat].double()
    p = torch.where(inside, p.clamp(0.0, 1.0), torch.zeros_like(p))
    log_miss = torch.zeros(M, T, dtype=torch.float64, device=points.device)
    log_miss.index_add_(0, mi, torch.log1p(-p.clamp(max=1.0 - 1e-12)))
    return 1.0 - torch.exp(log_miss)


class UndetectedOccupancy(Metric):
    """Mean probability that detected actors' forecasts place on missed pedestrians' futures.

    For every pedestrian the detector missed (the caller decides who: in :class:`PnPModule`, truths
    matched by no output detection within ``match_radius``, whether or not LiDAR saw them) and
    every valid future step, the probability :func:`forecast_probability_at` that the detections of
    its frame put on the actor-grid cell holding its true position. The metric is the mean over all
    such (pedestrian, step) pairs (the paper: 9.25 % without scene-to-actor messages, 5.46 % with;
    reported here as a fraction in [0, 1]). Higher means the actor forecasts cover more of what the
    detector missed.

    States (``sum``): ``prob_sum (T,)`` float64, ``step_count (T,)`` and ``missed`` (pedestrians
    with at least one valid step). ``compute()``: ``value`` (pair mean), ``value_final`` (last
    step), ``per_step (T,)``, ``count`` (missed pedestrians). No pair: NaN means, count 0.
    """

    is_differentiable = False
    higher_is_better = True
    full_state_update = False

    prob_sum: Tensor
    step_count: Tensor
    missed: Tensor

    def __init__(self, num_steps: int, actor_grid: BEVGrid, **kwargs) -> None:
        super().__init__(**kwargs)
        if num_steps < 1:
            raise ValueError("UndetectedOccupancy: num_steps must be positive")
        self.num_steps, self.actor_grid = int(num_steps), actor_grid
        T = self.num_steps
        self.add_state("prob_sum", torch.zeros(T, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("step_count", torch.zeros(T, dtype=torch.long), dist_reduce_fx="sum")
        self.add_state("missed", torch.zeros((), dtype=torch.long), dist_reduce_fx="sum")

    def update(
        self,
        pmf: Tensor,
        poses: Tensor,
        batch_idx: Tensor,
        missed_future: Tensor,
        missed_valid: Tensor,
        missed_batch: Tensor,
    ) -> None:
        """Add a batch: detections' ``pmf (D, T, h, w)``, ``poses (D, 3)``, ``batch_idx (D,)``; the
        missed pedestrians' ``missed_future (M, T, 2)`` (ego frame), ``missed_valid (M, T)``,
        ``missed_batch (M,)``."""
        check_probabilities("UndetectedOccupancy pmf", pmf)
        valid = missed_valid.bool()
        check_finite("UndetectedOccupancy future", missed_future[valid])
        future = torch.where(valid[..., None], missed_future, torch.zeros_like(missed_future))
        prob = forecast_probability_at(pmf, poses, batch_idx, future, missed_batch, self.actor_grid)
        dev = self.prob_sum.device
        prob, valid = prob.to(dev), valid.to(dev)
        self.prob_sum += torch.where(valid, prob, torch.zeros_like(prob)).sum(0)
        self.step_count += valid.sum(0)
        self.missed += valid.any(1).sum()

    def compute(self) -> dict[str, Tensor]:
        """See the class docstring."""
        n = self.step_count
        per_step = torch.where(n > 0, self.prob_sum / n.clamp_min(1), math.nan)
        total = n.sum()
        value = self.prob_sum.sum() / total if total > 0 else torch.tensor(math.nan).double()
        return {
            "value": value,
            "value_final": per_step[-1],
            "per_step": per_step,
            "count": self.missed.clone(),
        }
