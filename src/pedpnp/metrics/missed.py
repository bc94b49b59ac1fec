"""The missed pedestrians as a detection task on the scene map, and the false-alarm control of
their mean probability.

:class:`~pedpnp.metrics.coverage.MissedCoverage` reads a scene map at the missed pedestrians'
cells; a high reading there means little if the map is as high everywhere. The two metrics here
add the other side: :class:`MissedOccupancyAP` ranks the missed pedestrians' cells against the
empty ones (an AP), :class:`MissedRingControl` reads the same mean probability on empty cells
placed like the missed pedestrians (a control, so that a shift of the whole map shows as such).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor
from torchmetrics import Metric

from pedpnp.core.geometry import BEVGrid, rasterize_discs_batched
from pedpnp.metrics._checks import check_binary, check_finite
from pedpnp.metrics.coverage import check_frame_index, check_missed_inputs, counted_cells
from pedpnp.metrics.occupancy import binned_average_precision, logit_histograms


def _check_occupancy(name: str, occupancy: Tensor, probs: Tensor) -> None:
    if tuple(occupancy.shape) != tuple(probs.shape):
        raise ValueError(
            f"{name}: occupancy {tuple(occupancy.shape)} must be shaped like probs "
            f"{tuple(probs.shape)}"
        )
    check_binary(name, occupancy)


class MissedOccupancyAP(Metric):
    """Per-step AP of a scene map at finding the missed pedestrians' cells among the empty ones.

    Per frame and step the scene cells fall in three sets:

    * **positive**: occupied by a missed pedestrian (the caller decides who: the truths no kept
      detection matched), under the occupancy target's own rule
      (:func:`~pedpnp.core.geometry.rasterize_discs`: the cell centre within ``occupancy_radius``
      of the true centre, or the cell holding it), rasterised here from the missed truths alone
      (:func:`~pedpnp.core.geometry.rasterize_discs_batched`, all at once);
    * **negative**: occupied by no truth at all (``occupancy == 0``, the target);
    * **left out**: occupied by detected truths only. The detections already cover those, and a
      map that marks them (``P_agg`` does, by construction) must neither gain nor lose here.

    A cell that a missed and a detected truth both occupy is a positive: it holds a missed
    pedestrian, and leaving it out would drop the missed pedestrians walking beside detected ones
    (groups, crowds) from the metric.

    The scores are binned in logit space exactly as :class:`~pedpnp.metrics.occupancy.OccupancyAP`
    bins them (:func:`~pedpnp.metrics.occupancy.logit_histograms`, same ``num_bins`` and
    ``logit_max``) and the AP is :func:`~pedpnp.metrics.occupancy.binned_average_precision`, i.e.
    scikit-learn's ``average_precision_score`` of the scores quantised to their bins. States:
    ``pos_hist``, ``neg_hist`` ``(T, num_bins)`` long, ``sum`` reduce (constant memory, DDP
    reducible). One instance per map (the scene output, ``P_agg``).

    ``compute()`` returns float64 ``ap_per_step (T,)``, ``avg_map`` (mean over the steps with a
    positive), ``final_map`` (last step), ``num_pos (T,)``, ``num_neg (T,)`` and ``base_rate``
    (positives over positives and negatives, all steps: the AP of an uninformed map). A step
    without a positive (nothing missed, or every missed truth off the grid or invalid there) has AP
    NaN, undefined, not 0; nothing missed at all: every AP is NaN.

    Args:
        num_steps: future steps ``T``.
        scene_grid: the grid of the maps (``(H, W) = scene_grid.shape``).
        occupancy_radius: the disc radius (m) of the occupancy target (``data.occupancy_radius``,
            passed as ``metrics.occupancy_radius``), ``>= 0``.
        num_bins, logit_max: the score bins, as :class:`~pedpnp.metrics.occupancy.OccupancyAP`.
    """

    is_differentiable = False
    higher_is_better = True
    full_state_update = False

    pos_hist: Tensor
    neg_hist: Tensor

    def __init__(
        self,
        num_steps: int,
        scene_grid: BEVGrid,
        occupancy_radius: float,
        num_bins: int = 10000,
        logit_max: float = 16.0,
        **kwargs,
    ) -> None:
        super().__init__(**kwargs)
        if num_steps < 1 or num_bins < 1:
            raise ValueError("MissedOccupancyAP: num_steps and num_bins must be positive")
        if not float(occupancy_radius) >= 0.0:  # NaN fails too
            raise ValueError(
                f"MissedOccupancyAP: occupancy_radius must be >= 0 m, got {occupancy_radius}"
            )
        if not 0.0 < logit_max <= 30.0:
            raise ValueError(f"MissedOccupancyAP: logit_max must lie in (0, 30], got {logit_max}")
        self.num_steps, self.scene_grid = int(num_steps), scene_grid
        self.radius = float(occupancy_radius)
        self.num_bins, self.logit_max = int(num_bins), float(logit_max)
        shape = (self.num_steps, self.num_bins)
        for name in ("pos_hist", "neg_hist"):
            self.add_state(name, torch.zeros(shape, dtype=torch.long), dist_reduce_fx="sum")

    def masks(
        self, occupancy: Tensor, points: Tensor, valid: Tensor, point_batch: Tensor
    ) -> tuple[Tensor, Tensor]:
        """``(positive, counted)`` bool ``(B, T, H, W)`` of ``occupancy (B, T, H, W)`` and the
        missed truths ``points (M, T, 2)``, ``valid (M, T)``, ``point_batch (M,)``: the
        positives, and the cells that count at all (positives and negatives)."""
        missed = rasterize_discs_batched(
            points, valid, point_batch, occupancy.shape[0], self.scene_grid, self.radius
        ).to(occupancy.device)
        return missed, missed | (occupancy == 0)

    def update(
        self, probs: Tensor, occupancy: Tensor, points: Tensor, valid: Tensor, point_batch: Tensor
    ) -> None:
        """Add one batch.

        Args:
            probs: ``(B, T, H, W)`` probabilities in ``[0, 1]`` on ``scene_grid``.
            occupancy: ``(B, T, H, W)`` the occupancy target of every truth, 0/1.
            points: ``(M, T, 2)`` ego-frame future centres (m) of the ``M`` missed truths;
                entries where ``valid`` is False are never read.
            valid: ``(M, T)`` bool; point_batch: ``(M,)`` integer frame in ``[0, B)``.

        Raises ``ValueError`` on a wrong shape or dtype, a frame out of range, probabilities
        outside ``[0, 1]``, a target other than 0/1, or a non-finite valid point.
        """
        name = "MissedOccupancyAP"
        check_missed_inputs(
            name, self.num_steps, self.scene_grid, probs, points, valid, point_batch
        )
        _check_occupancy(name, occupancy, probs)
        dev = self.pos_hist.device
        positive, counted = self.masks(occupancy.to(dev), points.to(dev), valid, point_batch)
        hist = logit_histograms(probs, positive, self.num_bins, self.logit_max, counted, dev)
        self.neg_hist += hist[0]
        self.pos_hist += hist[1]

    def compute(self) -> dict[str, Tensor]:
        """See the class docstring."""
        ap = binned_average_precision(self.pos_hist, self.neg_hist)
        num_pos, num_neg = self.pos_hist.sum(-1).double(), self.neg_hist.sum(-1).double()
        total = num_pos.sum() + num_neg.sum()
        base = num_pos.sum() / total if total > 0 else torch.tensor(math.nan).double()
        return {
            "ap_per_step": ap,
            "avg_map": ap.nanmean(),
            "final_map": ap[-1],
            "num_pos": num_pos,
            "num_neg": num_neg,
            "base_rate": base.to(ap.device),
        }


def nearest_detection_distance(
    grid: BEVGrid, det_xy: Tensor, det_batch: Tensor, num_frames: int
) -> Tensor:
    """``(B, H * W)`` float64 distance (m) from each cell centre of ``grid`` (row-major) to the
    nearest of the detections ``det_xy (D, 2)`` of its frame (``det_batch (D,)``); 0 everywhere in
    a frame without a detection. One ``(D, H * W)`` distance table and a scatter ``amin``."""
    H, W = grid.shape
    dev = det_xy.device
    rows = torch.arange(H, device=dev, dtype=torch.float64)
    cols = torch.arange(W, device=dev, dtype=torch.float64)
    cx = (grid.x_min + (cols + 0.5) * grid.resolution)[None, :].expand(H, W).reshape(-1)
    cy = (grid.y_min + (rows + 0.5) * grid.resolution)[:, None].expand(H, W).reshape(-1)
    best = torch.full((num_frames, H * W), math.inf, dtype=torch.float64, device=dev)
    if det_xy.shape[0]:
        xy = det_xy.detach().double()
        d2 = (cx[None] - xy[:, :1]) ** 2 + (cy[None] - xy[:, 1:]) ** 2  # (D, HW)
        index = det_batch.to(dev).long()[:, None].expand(-1, H * W)
        best.scatter_reduce_(0, index, d2, reduce="amin")
    return torch.where(torch.isinf(best), 0.0, best.sqrt())


class MissedRingControl(Metric):
    """The false-alarm control of ``MissedCoverage``'s mean probability: for each missed
    (pedestrian, step) pair, the mean probability the map puts on **unoccupied** cells as far
    from the nearest kept detection as the pedestrian's cell (a ring), averaged over the pairs.

    For a counted pair (valid step, true centre on the grid: the pairs of
    :class:`~pedpnp.metrics.coverage.MissedCoverage`) of frame ``b`` and step ``t``, with ``c*`` the
    cell holding the true centre and ``d(c)`` the distance of cell ``c``'s centre to the nearest
    kept detection (its t0 centre) of frame ``b`` (:func:`nearest_detection_distance`), the ring is
    every cell ``c`` with ``occupancy[b, t, c] = 0`` and ``d(c*) - h <= d(c) <= d(c*) + h``,
    ``h = half_width * resolution`` (half a cell by default), and the pair's value is the mean of
    ``probs[b, t]`` over the ring. A frame without a kept detection has ``d = 0`` everywhere: its
    ring is every unoccupied cell of the step.

    Why this ring: both maps are made from the detections (``P_agg`` is the detected actors'
    forecasts; the scene node sees them through the messages), so their probability falls off with
    the distance to a detection. Missed pedestrians are often near a detected one (groups), where
    any map is high; the unoccupied cells at the same distance share that advantage and nothing
    else, so ``mean_prob - mean_prob_unoccupied`` is what the map knows about the missed
    pedestrians beyond "near a detection". A constant shift of the whole map raises both by the
    same amount. A ring around the pedestrian itself would instead penalise an honest spread of
    probability around it; the frame's mean over all empty cells is dominated by cells far from
    anyone. The detections are taken at t0 for every step (they have no future position).

    A pair whose ring holds no unoccupied cell (a missed pedestrian inside a crowd, near a
    detection) is not counted here: ``count`` says how many pairs the means cover.

    States (``sum`` reduce): ``prob_sum (T,)`` float64 (sum of the pairs' ring means), ``count
    (T,)`` long. ``compute()`` returns float64 ``mean_prob`` (over all counted pairs),
    ``mean_prob_final``, ``mean_prob_per_step (T,)`` and ``count``; a mean over no pair is NaN.

    Per batch: one sort of the cells by ``d`` per frame, cumulative sums of the unoccupied cells'
    probabilities in that order, and two ``searchsorted`` per pair: ``O(B T H W + M H W)``
    memory, no loop over pedestrians.
    """

    is_differentiable = False
    higher_is_better = None  # a control: read against MissedCoverage's mean, not on its own
    full_state_update = False

    prob_sum: Tensor
    count: Tensor

    def __init__(
        self, num_steps: int, scene_grid: BEVGrid, half_width: float = 0.5, **kwargs
    ) -> None:
        super().__init__(**kwargs)
        if num_steps < 1:
            raise ValueError(f"MissedRingControl: num_steps must be positive, got {num_steps}")
        if not float(half_width) >= 0.0:
            raise ValueError(f"MissedRingControl: half_width must be >= 0, got {half_width}")
        self.num_steps, self.scene_grid = int(num_steps), scene_grid
        self.half_width = float(half_width)
        T = self.num_steps
        self.add_state("prob_sum", torch.zeros(T, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("count", torch.zeros(T, dtype=torch.long), dist_reduce_fx="sum")

    def ring_means(
        self,
        probs: Tensor,
        occupancy: Tensor,
        points: Tensor,
        valid: Tensor,
        point_batch: Tensor,
        det_xy: Tensor,
        det_batch: Tensor,
    ) -> tuple[Tensor, Tensor]:
        """``(mean (M, T) float64, ok (M, T) bool)``: each pair's ring mean (0 where not ok) and
        whether it counts (a counted pair with a non-empty ring). Inputs as :meth:`update`."""
        B, T = probs.shape[:2]
        H, W = self.scene_grid.shape
        dev = probs.device
        dist = nearest_detection_distance(self.scene_grid, det_xy.to(dev), det_batch, B)
        order = dist.argsort(-1)  # (B, HW): cells by distance
        sorted_d = dist.gather(-1, order)
        by_dist = order[:, None, :].expand(-1, T, -1)
        free = (occupancy.reshape(B, T, H * W) == 0).gather(-1, by_dist)
        p = probs.detach().reshape(B, T, H * W).double().gather(-1, by_dist)
        # cumulative sums with a leading 0: the cells [lo, hi) sum to cs[hi] - cs[lo]
        cs_p = F.pad(torch.where(free, p, 0.0).cumsum(-1), (1, 0))
        cs_n = F.pad(free.long().cumsum(-1), (1, 0))
        valid = valid.to(dev)
        counted, rows, cols = counted_cells(self.scene_grid, points, valid)
        frames = point_batch.to(dev).long()
        d_p = dist[frames[:, None], rows * W + cols]  # (M, T): the pedestrian's cell
        h = self.half_width * self.scene_grid.resolution
        seq = sorted_d[frames]  # (M, HW)
        lo = torch.searchsorted(seq, d_p - h, side="left")
        hi = torch.searchsorted(seq, d_p + h, side="right")
        f, s = frames[:, None], torch.arange(T, device=dev)[None, :]
        total = cs_p[f, s, hi] - cs_p[f, s, lo]
        n = cs_n[f, s, hi] - cs_n[f, s, lo]
        ok = counted & (n > 0)
        return torch.where(ok, total / n.clamp_min(1), 0.0), ok

    def update(
        self,
        probs: Tensor,
        occupancy: Tensor,
        points: Tensor,
        valid: Tensor,
        point_batch: Tensor,
        det_xy: Tensor,
        det_batch: Tensor,
    ) -> None:
        """Add one batch.

        Args:
            probs: ``(B, T, H, W)`` probabilities in ``[0, 1]`` on ``scene_grid``.
            occupancy: ``(B, T, H, W)`` the occupancy target of every truth, 0/1.
            points, valid, point_batch: the missed truths, as
                :meth:`MissedOccupancyAP.update`.
            det_xy: ``(D, 2)`` ego-frame centres (m) of the kept detections.
            det_batch: ``(D,)`` integer frame of each detection, in ``[0, B)``.

        Raises ``ValueError`` on a wrong shape or dtype, a frame out of range, probabilities
        outside ``[0, 1]``, a target other than 0/1 or a non-finite valid point or detection.
        """
        name = "MissedRingControl"
        check_missed_inputs(
            name, self.num_steps, self.scene_grid, probs, points, valid, point_batch
        )
        _check_occupancy(name, occupancy, probs)
        D = int(det_xy.shape[0]) if det_xy.ndim else -1
        if det_xy.ndim != 2 or det_xy.shape[1] != 2:
            raise ValueError(f"{name}: det_xy must be (D, 2), got {tuple(det_xy.shape)}")
        check_frame_index(f"{name}: det_batch", det_batch, D, probs.shape[0])
        check_finite(f"{name} det_xy", det_xy)
        mean, ok = self.ring_means(probs, occupancy, points, valid, point_batch, det_xy, det_batch)
        sdev = self.prob_sum.device
        self.prob_sum += mean.sum(0).to(sdev)
        self.count += ok.sum(0).to(sdev)

    def compute(self) -> dict[str, Tensor]:
        """See the class docstring."""
        n = self.count
        nan = torch.full_like(self.prob_sum, math.nan)
        per_step = torch.where(n > 0, self.prob_sum / n.clamp_min(1), nan)
        total = n.sum()
        mean = self.prob_sum.sum() / total if total > 0 else nan[0].clone()
        return {
            "mean_prob": mean,
            "mean_prob_final": per_step[-1],
            "mean_prob_per_step": per_step,
            "count": total.double(),
        }
