"""Actor-motion metrics: NLL per step over all true positives, and the full suite at a recall point.

Off-grid truths (a future position outside the actor grid) are scored, never dropped
(docs/metrics.md, "Off-grid truths"): their NLL is that of the *border cell* where the segment
from the actor's origin to the truth leaves the grid (:func:`onto_grid`, the cell the training
loss targets for them, :func:`pedpnp.training.losses.grid_border_future`), and every distance is
taken to the true position, which is defined off the grid too.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor
from torchmetrics import Metric

from pedpnp.core.geometry import BEVGrid
from pedpnp.metrics._checks import cat_state, check_finite


def onto_grid(xy: Tensor, grid: BEVGrid) -> Tensor:
    """Points ``(..., 2)`` in the actor frame with the off-grid ones moved onto the border cell.

    A point outside ``grid`` is moved along the ray from the actor's origin ``(0, 0)`` until it
    lies on the centre line of the outermost ring of cells (``resolution / 2`` inside the edge):
    ``s * xy`` with the largest ``s`` in ``(0, 1]`` that stays there, so the cell keeps the
    truth's direction. On-grid points are returned unchanged and NaN stays NaN. Where the origin
    is not inside that ring's interior (a grid shifted past the actor), the point is clamped to it
    instead (the nearest border cell).
    """
    half = 0.5 * grid.resolution
    lo = xy.new_tensor([grid.x_min + half, grid.y_min + half])
    hi = xy.new_tensor([grid.x_max - half, grid.y_max - half])
    # per-axis scale that brings the coordinate back to [lo, hi] along the ray (1 where inside)
    over = xy > hi
    under = xy < lo
    limit = torch.where(over, hi.expand_as(xy), lo.expand_as(xy))
    safe = torch.where(over | under, xy, torch.ones_like(xy))
    scale = torch.where(over | under, limit / safe, torch.ones_like(xy)).amin(-1, keepdim=True)
    ray_ok = bool((lo < 0).all() and (hi > 0).all())
    moved = scale.clamp(0.0, 1.0) * xy if ray_ok else xy
    moved = torch.minimum(torch.maximum(moved, lo), hi)  # exact border despite rounding
    return torch.where(grid.contains(xy)[..., None] | torch.isnan(xy), xy, moved)


def cell_nll(pmf: Tensor, targets: Tensor, grid: BEVGrid, eps: float = 1e-30) -> Tensor:
    """``(N, T)`` float64 ``-log max(p_c, eps)`` of the cell ``c`` holding each target of
    ``targets (N, T, 2)`` under ``pmf (N, T, h, w)``; an off-grid target scores its border cell
    (:func:`onto_grid`)."""
    n, t, h, w = pmf.shape
    rc = grid.pixel_index(onto_grid(targets.detach().double(), grid))
    flat = (rc[..., 0].clamp(0, h - 1) * w + rc[..., 1].clamp(0, w - 1)).long()
    p = pmf.detach().double().reshape(n, t, h * w).gather(2, flat[..., None])[..., 0]
    return -torch.log(p.clamp_min(eps))


class MotionNLL(Metric):
    """Mean NLL of the ground-truth cell over matched true positives, per step and overall.

    States (all ``sum`` reduce): ``nll_sum`` ``(T,)`` float64, ``step_count`` ``(T,)`` long (valid
    (actor, step) pairs), ``outside_count`` ``(T,)`` long (of them, off the actor grid),
    ``actor_count`` / ``outside_actors`` () long (actors with at least one valid / off-grid step).

    ``compute()`` returns ``{"nll": mean over all valid (actor, step) pairs, "nll_final": mean over
    valid actors at the last step, "nll_per_step": (T,), "count": number of actors, "outside":
    actors with an off-grid valid step, "pairs", "outside_pairs": valid / off-grid pairs}``. The
    caller scores off-grid pairs (:func:`cell_nll`'s border cell); they are in every mean. A mean
    over no pairs is NaN (never 0, which would look like a perfect forecast); ``count`` is then 0.
    Entries where ``valid`` is False are never read (NaN / inf there are harmless).
    """

    is_differentiable = False
    higher_is_better = False
    full_state_update = False

    nll_sum: Tensor
    step_count: Tensor
    outside_count: Tensor
    actor_count: Tensor
    outside_actors: Tensor

    def __init__(self, num_steps: int, **kwargs) -> None:
        super().__init__(**kwargs)
        if num_steps < 1:
            raise ValueError("MotionNLL: num_steps must be positive")
        self.num_steps = int(num_steps)
        T = self.num_steps
        self.add_state("nll_sum", default=torch.zeros(T, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("step_count", default=torch.zeros(T, dtype=torch.long), dist_reduce_fx="sum")
        self.add_state(
            "outside_count", default=torch.zeros(T, dtype=torch.long), dist_reduce_fx="sum"
        )
        for name in ("actor_count", "outside_actors"):
            self.add_state(name, default=torch.zeros((), dtype=torch.long), dist_reduce_fx="sum")

    def update(
        self, nll: Tensor, valid: Tensor | None = None, outside: Tensor | None = None
    ) -> None:
        """Add ``nll`` ``(M, T)`` per-step NLLs with ``valid`` ``(M, T)`` bool (None: all valid) and
        ``outside`` ``(M, T)`` bool, the truths off the actor grid (None: none)."""
        if nll.ndim != 2 or nll.shape[1] != self.num_steps:
            raise ValueError(
                f"MotionNLL: nll must be (M, {self.num_steps}), got {tuple(nll.shape)}"
            )
        dev = self.nll_sum.device
        nll = nll.detach().to(dev, torch.float64)
        valid = torch.ones_like(nll, dtype=torch.bool) if valid is None else valid.to(dev).bool()
        if valid.shape != nll.shape:
            raise ValueError(f"MotionNLL: valid {tuple(valid.shape)} != nll {tuple(nll.shape)}")
        off = valid & (torch.zeros_like(valid) if outside is None else outside.to(dev).bool())
        self.nll_sum += torch.where(valid, nll, torch.zeros_like(nll)).sum(0)
        self.step_count += valid.sum(0)
        self.outside_count += off.sum(0)
        self.actor_count += valid.any(1).sum()
        self.outside_actors += off.any(1).sum()

    def compute(self) -> dict[str, Tensor]:
        """See the class docstring; float64 means, NaN where nothing was counted."""
        nan = torch.full_like(self.nll_sum, float("nan"))
        per_step = torch.where(
            self.step_count > 0, self.nll_sum / self.step_count.clamp_min(1), nan
        )
        total = self.step_count.sum()
        mean = self.nll_sum.sum() / total if total > 0 else nan[0]
        return {
            "nll": mean,
            "nll_final": per_step[-1],
            "nll_per_step": per_step,
            "count": self.actor_count.clone(),
            "outside": self.outside_actors.clone(),
            "pairs": total.clone(),
            "outside_pairs": self.outside_count.sum(),
        }


def motion_errors(
    pmf: Tensor, targets: Tensor, actor_grid: BEVGrid, top_m: int = 25, eps: float = 1e-30
) -> dict[str, Tensor]:
    """Per-actor, per-step forecast errors on the actor grid, all batched.

    Args:
        pmf: ``(N, T, h, w)`` probabilities over ``actor_grid`` cells (each actor's own frame).
        targets: ``(N, T, 2)`` true positions in the same actor frames (metres).
        actor_grid: the grid ``pmf`` lives on.
        top_m: number of most probable cells for ``min_rmse``.
        eps: NLL floor: ``nll = -log(max(p, eps))`` so a zero-probability cell stays finite.

    Returns ``(N, T)`` float64 tensors: ``nll`` of the cell containing the truth,
    ``expected_rmse = sum_c p_c d_c / sum_c p_c`` (``d_c`` the distance from cell ``c``'s centre to
    the truth; the normalisation is a no-op for a categorical head, whose pmf sums to 1),
    ``argmax_rmse`` (distance from the most probable cell's centre; ties: lowest flat index),
    ``min_rmse`` (smallest distance among the ``top_m`` most probable cells; ties in probability
    broken by the lower flat index), ``mean_dist`` (distance from the pmf's mean position
    ``sum_c p_c x_c / sum_c p_c``: the expected trajectory's displacement error),
    ``stationary_dist`` (the truth's distance from the frame's origin: the error of a forecast that
    holds the actor where it was detected, a floor any motion model should beat) and bool
    ``inside`` (truth on the grid). Where ``inside`` is False the NLL is that of the border cell in
    the truth's direction (:func:`cell_nll`) and the distances are to the true (off-grid) position.
    """
    n, t, h, w = pmf.shape
    if targets.shape != (n, t, 2):
        raise ValueError(f"motion_errors: targets {tuple(targets.shape)} != ({n}, {t}, 2)")
    if (h, w) != actor_grid.shape:
        raise ValueError(f"motion_errors: pmf cells {(h, w)} != actor grid {actor_grid.shape}")
    p = pmf.detach().double().reshape(n, t, h * w)
    xy = targets.detach().double()
    centres = actor_grid.cell_centres(pmf.device).double().reshape(1, 1, h * w, 2)
    dist = torch.linalg.vector_norm(centres - xy[:, :, None, :], dim=-1)  # (N, T, hw)
    inside = actor_grid.contains(xy)
    nll = cell_nll(pmf, xy, actor_grid, eps)
    mass = p.sum(-1)
    expected = (p * dist).sum(-1) / mass.clamp_min(eps)
    mean_xy = (p[..., None] * centres).sum(-2) / mass.clamp_min(eps)[..., None]
    mean_dist = torch.linalg.vector_norm(mean_xy - xy, dim=-1)
    argmax = dist.gather(2, p.argmax(-1, keepdim=True))[..., 0]
    m = min(int(top_m), h * w)
    order = torch.sort(p, dim=-1, descending=True, stable=True).indices[..., :m]
    min_rmse = dist.gather(2, order).amin(-1)
    return {
        "nll": nll,
        "expected_rmse": expected,
        "argmax_rmse": argmax,
        "min_rmse": min_rmse,
        "mean_dist": mean_dist,
        "stationary_dist": torch.linalg.vector_norm(xy, dim=-1),
        "inside": inside,
    }


def recall_threshold(tp_scores: Tensor, num_gt: int, recall: float) -> float:
    """The score threshold at which detection recall first reaches ``recall``.

    ``recall(tau) = #{true positives with score >= tau} / num_gt``. Returns the largest ``tau`` with
    ``recall(tau) >= recall``: the score of the ``ceil(recall * num_gt)``-th best true positive
    (ties included, so slightly more may pass). NaN when ``num_gt == 0`` or the recall is never
    reached (too few true positives).
    """
    k = math.ceil(recall * num_gt - 1e-9)
    if num_gt <= 0 or tp_scores.numel() < max(k, 1):
        return math.nan
    if k == 0:
        return math.inf
    return float(torch.sort(tp_scores.double(), descending=True).values[k - 1])


_ERRORS = (
    ("nll", "nll"),
    ("exp", "expected_rmse"),
    ("arg", "argmax_rmse"),
    ("mmin", "min_rmse"),
    ("mean", "mean_dist"),
    ("stat", "stationary_dist"),
)
#: The trajectories ADE / FDE are taken of: the per-step most probable cell, the pmf's mean and
#: the detected position held (stationary).
_TRAJECTORIES = (
    ("argmax", "argmax_rmse"),
    ("mean", "mean_dist"),
    ("stationary", "stationary_dist"),
)


class MotionAtRecall(Metric):
    """Actor-motion metrics on true-positive detections at a common detection-recall point.

    One pass over the evaluation set. :meth:`update` keeps, per detection, its score and whether it
    is a true positive (``gt_index >= 0``, which truth it matched is kept too), and per true
    positive its per-step errors from :func:`motion_errors` (NLL, expected / argmax / min-of-top-M
    distance), whether each step is valid and whether its truth is off the actor grid; optionally
    the same errors of a reference forecast (the constant-velocity oracle) on the same pairs. All
    states are 1-D float lists (``cat``) or ``sum`` counters, so they gather under DDP.

    ``compute()`` finds the score threshold ``tau`` at which detection recall over the whole set is
    ``recall`` (:func:`recall_threshold`; recall is relative to ``num_gt``, the truths the caller
    counts as positives, e.g. pedestrians with LiDAR points), then averages over the true positives
    with ``score >= tau``:

    * ``nll``, ``expected_rmse``, ``argmax_rmse``, ``min_rmse``: mean over every valid (actor,
      step) pair, off-grid truths included (scored by :func:`motion_errors`: the border cell's NLL,
      distances to the true position); ``*_final`` at the last step; ``*_per_step`` ``(T,)``. The
      "RMSE"s are the paper's names for per-actor Euclidean errors (metres), averaged (not a root
      of a mean square). ``mean_dist``: the distance of the pmf's mean position.
    * ``ade_argmax`` / ``ade_mean``: the trajectory-forecasting literature's average displacement
      error of the argmax and of the expected (mean) trajectory, per actor the mean over its valid
      steps, then the mean over actors; ``fde_argmax`` / ``fde_mean``: the displacement at the last
      step, over the actors valid there (``argmax_rmse_final``, ``mean_dist_final``);
      ``ade_stationary`` / ``fde_stationary`` the same for the actor held at its detected position.
    * ``count`` true positives at or above ``tau``; ``outside`` how many of them had their truth
      off the actor grid at a valid step; ``count_per_step`` / ``outside_per_step`` ``(T,)`` valid
      / off-grid pairs per step (one per actor); ``pairs`` / ``outside_pairs`` their totals, the
      pairs behind the means.
    * ``reference_*``: the same means and counts for the reference forecast, over the pairs of the
      true positives that have one (``reference_ok``; none: NaN means and zero counts);
      ``reference_excluded`` the true positives at or above ``tau`` without one.
    * ``threshold`` (``tau``), ``recall`` (achieved, >= the target), ``precision`` at ``tau``
      (over all detections kept), ``num_gt``.

    ``fixed_threshold`` (attribute, default None) replaces the search for ``tau``: the caller sets
    it when the detections were already cut at an operating point found elsewhere (validation), so
    the means cover every true positive at or above it (``-inf``: all of them) and ``recall`` /
    ``precision`` are what that threshold reached on this set.

    Edge cases: no truth, or the target recall never reached -> ``threshold`` NaN, every mean NaN,
    counts 0 (the comparison point does not exist; it is not silently moved). A mean over no pair
    is NaN. NaN scores, pmfs or targets of true positives raise ``ValueError``.
    """

    fixed_threshold: float | None = None

    is_differentiable = False
    higher_is_better = False
    full_state_update = False

    def __init__(
        self,
        num_steps: int,
        actor_grid: BEVGrid,
        recall: float = 0.7,
        top_m: int = 25,
        **kwargs,
    ) -> None:
        super().__init__(**kwargs)
        if num_steps < 1 or not 0.0 < recall <= 1.0 or top_m < 1:
            raise ValueError("MotionAtRecall: num_steps, top_m >= 1 and recall in (0, 1] needed")
        self.num_steps, self.actor_grid = int(num_steps), actor_grid
        self.recall, self.top_m = float(recall), int(top_m)
        errors = [name for name, _ in _ERRORS] + [f"ref_{name}" for name, _ in _ERRORS]
        for name in ("det_score", "det_tp", "tp_score", "tp_gt", *errors):
            self.add_state(name, default=[], dist_reduce_fx="cat")
        for name in ("evaluable", "outside", "ref_ok"):
            self.add_state(name, default=[], dist_reduce_fx="cat")
        self.add_state("num_gt", default=torch.zeros((), dtype=torch.long), dist_reduce_fx="sum")

    def update(
        self,
        scores: Tensor,
        gt_index: Tensor,
        pmf: Tensor,
        targets: Tensor,
        valid: Tensor,
        num_gt: int | Tensor,
        nll: Tensor | None = None,
        reference: Tensor | None = None,
        reference_ok: Tensor | None = None,
    ) -> None:
        """Add one batch.

        Args:
            scores: ``(D,)`` detection scores.
            gt_index: ``(D,)`` index of the matched truth, ``-1`` for a false positive (each truth
                matched at most once, e.g. by :func:`~pedpnp.metrics.greedy_match`).
            pmf: ``(D, T, h, w)`` forecasts (or ``(P, T, h, w)`` for the ``P`` true positives only,
                in detection order); targets ``(D or P, T, 2)`` the matched truths' future
                positions in each detection's actor frame; valid ``(D or P, T)`` bool.
            num_gt: positives (truths) of this batch, for the recall.
            nll: ``(D or P, T)`` the head's own NLL of the targets on the grid (a Gaussian head
                scores the target's cell without the pmf's truncation); None: read from ``pmf``.
                Off-grid targets are always scored on ``pmf`` (the border cell).
            reference: ``(D or P, T, h, w)`` a reference forecast (constant velocity) scored on
                the same pairs; None: this batch has none.
            reference_ok: ``(D or P,)`` bool, the rows that have a reference (the others, e.g. an
                actor without a past velocity, are excluded from the reference means and counted
                in ``reference_excluded``; their ``reference`` rows are not read); None: all.
        """
        D, T = int(scores.shape[0]), self.num_steps
        check_finite("MotionAtRecall scores", scores)
        tp = gt_index.reshape(D) >= 0
        P = int(tp.sum())
        if pmf.shape[0] == D and P != D:
            pmf, targets, valid = pmf[tp], targets[tp], valid[tp]
            nll = None if nll is None else nll[tp]
            reference = None if reference is None else reference[tp]
            reference_ok = None if reference_ok is None else reference_ok.reshape(D)[tp]
        if pmf.shape[0] != P or pmf.shape[1] != T:
            raise ValueError(f"MotionAtRecall: pmf {tuple(pmf.shape)} for {P} TPs, {T} steps")
        if reference is not None and reference.shape != pmf.shape:
            raise ValueError(f"MotionAtRecall: reference {tuple(reference.shape)} != pmf")
        check_finite("MotionAtRecall pmf", pmf)
        check_finite("MotionAtRecall targets", targets)
        dev = self.num_gt.device
        self.det_score.append(scores.detach().float().reshape(D).to(dev))
        self.det_tp.append(tp.float().to(dev))
        self.tp_score.append(scores.detach().float().reshape(D)[tp].to(dev))
        self.tp_gt.append(gt_index.reshape(D)[tp].float().to(dev))
        err = motion_errors(pmf, targets, self.actor_grid, self.top_m)
        if nll is not None:
            if nll.shape != err["nll"].shape:
                raise ValueError(
                    f"MotionAtRecall: nll {tuple(nll.shape)} for pmf {tuple(pmf.shape)}"
                )
            err["nll"] = torch.where(err["inside"], nll.to(err["nll"]), err["nll"])
        ref_ok = torch.full((P,), reference is not None, dtype=torch.bool, device=pmf.device)
        if reference is not None and reference_ok is not None:
            if reference_ok.shape != (P,):
                raise ValueError(f"MotionAtRecall: reference_ok {tuple(reference_ok.shape)}")
            ref_ok = reference_ok.to(pmf.device).bool()
            reference = torch.where(ref_ok[:, None, None, None], reference, 0.0)
        if reference is not None:
            check_finite("MotionAtRecall reference", reference)
            ref = motion_errors(reference, targets, self.actor_grid, self.top_m)
        else:
            ref = {key: torch.zeros_like(err[key]) for _, key in _ERRORS}
        for name, key in _ERRORS:
            getattr(self, name).append(err[key].float().reshape(-1).to(dev))
            getattr(self, f"ref_{name}").append(ref[key].float().reshape(-1).to(dev))
        self.evaluable.append(valid.bool().float().reshape(-1).to(dev))
        self.outside.append((valid.bool() & ~err["inside"]).float().reshape(-1).to(dev))
        self.ref_ok.append(ref_ok.float().to(dev))
        self.num_gt += int(num_gt)

    def _cat(self, name: str) -> Tensor:
        return cat_state(getattr(self, name), self.num_gt.device)

    def _means(self, prefix: str, ok: Tensor, off: Tensor) -> dict[str, Tensor]:
        """Means over the pairs ``ok (P, T)`` of the error states named ``prefix + name``, and
        the counts (``off`` the off-grid pairs among them)."""
        T = self.num_steps
        n_step = ok.sum(0)
        out: dict[str, Tensor] = {}
        masked: dict[str, Tensor] = {}
        for name, key in _ERRORS:
            v = self._cat(prefix + name).double().reshape(-1, T)
            v = masked[key] = torch.where(ok, v, torch.zeros_like(v))
            per_step = torch.where(n_step > 0, v.sum(0) / n_step.clamp_min(1), math.nan)
            total = n_step.sum()
            out[key] = v.sum() / total if total > 0 else torch.tensor(math.nan, dtype=v.dtype)
            out[f"{key}_final"] = per_step[-1]
            out[f"{key}_per_step"] = per_step
        n_actor = ok.sum(1)
        has = n_actor > 0
        for traj, key in _TRAJECTORIES:
            per_actor = masked[key].sum(1) / n_actor.clamp_min(1)
            nan = torch.tensor(math.nan, dtype=torch.float64)
            out[f"ade_{traj}"] = per_actor[has].mean() if bool(has.any()) else nan
            out[f"fde_{traj}"] = out[f"{key}_final"]
        out.update(
            count=ok.any(1).sum(),
            outside=off.any(1).sum(),
            count_per_step=n_step,
            outside_per_step=off.sum(0),
            pairs=n_step.sum(),
            outside_pairs=off.sum(),
        )
        return out

    def compute(self) -> dict[str, Tensor]:
        """See the class docstring; float64 values."""
        T = self.num_steps
        num_gt = int(self.num_gt)
        tp_score = self._cat("tp_score").double()
        tau = (
            recall_threshold(tp_score, num_gt, self.recall)
            if self.fixed_threshold is None
            else float(self.fixed_threshold)
        )
        keep = (
            tp_score >= tau if not math.isnan(tau) else torch.zeros_like(tp_score, dtype=torch.bool)
        )
        ok = self._cat("evaluable").reshape(-1, T).bool() & keep[:, None]
        off = self._cat("outside").reshape(-1, T).bool() & keep[:, None]
        out = self._means("", ok, off)
        ref_ok = self._cat("ref_ok").bool()[:, None]
        for key, val in self._means("ref_", ok & ref_ok, off & ref_ok).items():
            out[f"reference_{key}"] = val
        out["reference_count"] = (keep & ref_ok[:, 0]).sum()
        out["reference_excluded"] = (keep & ~ref_ok[:, 0]).sum()
        det_score, det_tp = self._cat("det_score").double(), self._cat("det_tp")
        kept = (
            det_score >= tau
            if not math.isnan(tau)
            else torch.zeros_like(det_score, dtype=torch.bool)
        )
        n_keep = int(keep.sum())
        f64 = {"dtype": torch.float64}
        out.update(
            count=torch.tensor(n_keep),
            threshold=torch.tensor(tau, **f64),
            recall=torch.tensor(n_keep / num_gt if num_gt and n_keep else math.nan, **f64),
            precision=torch.tensor(
                float(det_tp[kept].sum()) / int(kept.sum()) if int(kept.sum()) else math.nan, **f64
            ),
            num_gt=self.num_gt.clone(),
        )
        return out
