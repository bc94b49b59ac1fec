"""Every evaluation metric of one split, and the one producer of the ``metrics.json`` keys.

The keys, their definitions and formulas are in ``docs/metrics.md``; ``tests/unit/metrics/
test_suite.py`` checks that every key :meth:`PnPMetrics.compute` produces is listed there.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Any, Protocol

import torch
from torch import Tensor, nn
from torchmetrics import MeanMetric, Metric, SumMetric

from pedpnp.core.geometry import BEVGrid, world_to_actor
from pedpnp.metrics.calibration import OccupancyCalibration
from pedpnp.metrics.coverage import MissedCoverage
from pedpnp.metrics.detection import DetectionAP
from pedpnp.metrics.matching import greedy_match
from pedpnp.metrics.missed import MissedOccupancyAP, MissedRingControl
from pedpnp.metrics.motion import MotionAtRecall, MotionNLL, cell_nll
from pedpnp.metrics.occupancy import OccupancyAP
from pedpnp.metrics.operating_point import OperatingPoint
from pedpnp.metrics.reference import constant_velocity_pmf
from pedpnp.metrics.undetected import UndetectedOccupancy
from pedpnp.models.motion.categorical import HeadOutput


class BatchLike(Protocol):
    """The fields of :class:`pedpnp.data.types.Batch` the metrics read (``metrics`` may not
    import ``data``): ``gt_boxes (N, 5)``, ``gt_future (N, T, 2)``, ``gt_future_valid (N, T)``,
    ``gt_num_points (N,)``, ``batch_idx (N,)``, ``occupancy (B, T, Hs, Ws)``; optionally
    ``gt_velocity (N, 2)`` (read with ``getattr``: None or absent = no reference)."""

    @property
    def gt_boxes(self) -> Tensor: ...
    @property
    def gt_future(self) -> Tensor: ...
    @property
    def gt_future_valid(self) -> Tensor: ...
    @property
    def gt_num_points(self) -> Tensor: ...
    @property
    def batch_idx(self) -> Tensor: ...
    @property
    def occupancy(self) -> Tensor: ...
    @property
    def num_frames(self) -> int: ...


class DetectionsLike(Protocol):
    """:class:`pedpnp.models.detection.Detections`: ``boxes (D, 5)``, ``scores (D,)``,
    ``batch_idx (D,)``."""

    @property
    def boxes(self) -> Tensor: ...
    @property
    def scores(self) -> Tensor: ...
    @property
    def batch_idx(self) -> Tensor: ...


def _per_step(v: dict[str, float], name: str, values: Tensor) -> None:
    """``v[f"{name}_step{t}"]`` for the 1-based steps of ``values (T,)``."""
    for t in range(values.shape[0]):
        v[f"{name}_step{t + 1}"] = float(values[t])


def match_detections(
    det: DetectionsLike, batch: BatchLike, radius: float, truths: Tensor | None = None
) -> Tensor:
    """``(D,)`` index into ``truths`` (default: all of ``batch``'s truths) of each detection's
    greedy centre-distance match within ``radius`` metres, -1 for none (:func:`greedy_match`)."""
    idx = slice(None) if truths is None else truths
    return greedy_match(
        det.boxes[:, :2],
        det.scores,
        det.batch_idx,
        batch.gt_boxes[idx, :2],
        batch.batch_idx[idx],
        radius,
    )


def missed_truths(det: DetectionsLike, batch: BatchLike, radius: float) -> Tensor:
    """``(N,)`` bool: the truths of ``batch`` that no detection of ``det`` matched within
    ``radius`` metres (:func:`match_detections`), seen by LiDAR or not."""
    match = match_detections(det, batch, radius)
    matched = torch.zeros(batch.gt_boxes.shape[0], dtype=torch.bool, device=det.boxes.device)
    matched[match[match >= 0]] = True
    return ~matched


class PnPMetrics(nn.Module):
    """The metrics of one evaluation split (val or test) of a PnP model: ``update`` per batch,
    ``compute`` the flat ``metrics.json`` scalars (docs/metrics.md) and the curves.

    A plain :class:`torch.nn.Module` holding the torchmetrics, not a ``MetricCollection``: its
    members take different inputs (the scene output and ``P_agg``; all detections and the kept
    ones; matched and missed truths), which a collection's one shared ``update(*args)`` cannot
    feed, and ``compute`` needs what the metrics cannot know (the operating point the pass
    applied). Being a module, its metrics move with the LightningModule's device; each keeps its
    own ``sum`` / ``cat`` states with their ``dist_reduce_fx``, reduced over DDP ranks by its own
    ``compute`` (``curves`` and ``OperatingPoint.at`` under ``sync_context``). The states are not
    persistent: checkpoints do not hold them.

    Args:
        num_steps: future steps T.
        actor_grid, scene_grid: the actor RoI grid and the scene output grid.
        match_radius: centre distance (m) for detection-to-truth matching.
        min_points: LiDAR returns a truth needs to be detectable (a positive of detection AP and of
            the recall point; the others are ignored there).
        ap_thresholds: detection-AP centre distances (m).
        recall_point: the detection recall at which motion metrics are taken.
        calibration_bins: equal-width reliability bins.
        ap_bins: score histogram bins of the scene AP.
        min_rmse_top_m: M of ``min_rmse@M``.
        coverage_threshold: missed-pedestrian coverage counts a cell at this probability.
        max_recall_min_prob: ``scene_max_recall`` / ``agg_max_recall`` count an occupied cell at
            this probability or more.
        occupancy_radius: the occupancy target's disc radius (m, ``data.occupancy_radius``):
            the missed-pedestrian AP rasterises the missed truths with it.

    The constant-velocity reference (``reference_cv_*``) is scored once :meth:`set_reference`
    gave it a sigma (fitted on the training split); until then, and on batches without
    ``gt_velocity``, its means are NaN and its counts 0.
    """

    def __init__(
        self,
        num_steps: int,
        actor_grid: BEVGrid,
        scene_grid: BEVGrid,
        *,
        match_radius: float,
        min_points: int,
        ap_thresholds: tuple[float, ...] = (0.3, 0.5),
        recall_point: float = 0.7,
        calibration_bins: int = 10,
        ap_bins: int = 10000,
        min_rmse_top_m: int = 25,
        coverage_threshold: float = 0.5,
        max_recall_min_prob: float = 0.01,
        occupancy_radius: float = 0.3,
    ) -> None:
        super().__init__()
        self.num_steps, self.match_radius = int(num_steps), float(match_radius)
        self.min_points, self.top_m = int(min_points), int(min_rmse_top_m)
        self.actor_grid = actor_grid
        T = self.num_steps
        self.parts = nn.ModuleDict(
            {
                "det": DetectionAP(thresholds=tuple(ap_thresholds)),
                "scene": OccupancyAP(T, ap_bins, recall_min_prob=max_recall_min_prob),
                # P_agg of the actor forecasts: the recall-vs-threshold comparison
                "agg": OccupancyAP(T, ap_bins, recall_min_prob=max_recall_min_prob),
                "calib": OccupancyCalibration(T, calibration_bins),
                "motion": MotionNLL(num_steps=T),
                "motion_at_recall": MotionAtRecall(T, actor_grid, recall_point, self.top_m),
                "undetected": UndetectedOccupancy(T, actor_grid),
                "op": OperatingPoint(recall_point),
                # scene output and P_agg on the pedestrians no kept detection matched
                "missed_scene": MissedCoverage(T, scene_grid, float(coverage_threshold)),
                "missed_agg": MissedCoverage(T, scene_grid, float(coverage_threshold)),
                # the missed pedestrians' cells ranked against the empty ones (AP) ...
                "missed_scene_ap": MissedOccupancyAP(T, scene_grid, occupancy_radius, ap_bins),
                "missed_agg_ap": MissedOccupancyAP(T, scene_grid, occupancy_radius, ap_bins),
                # ... and the missed mean probability read on empty cells (its control)
                "missed_scene_ring": MissedRingControl(T, scene_grid),
                "missed_agg_ring": MissedRingControl(T, scene_grid),
                # share of occupied pixels: the AP of an uninformed predictor
                "occupied": MeanMetric(),
                "frames": SumMetric(),
            }
        )
        self.reference_sigma: Tensor | None = None
        self.reference_dt = 0.0

    def set_reference(self, sigma: Tensor | None, dt: float) -> None:
        """The constant-velocity reference's per-step sigma ``(T,)`` (metres; None: no
        reference) and the seconds per step."""
        if sigma is not None and tuple(sigma.shape) != (self.num_steps,):
            raise ValueError(f"set_reference: sigma {tuple(sigma.shape)}, {self.num_steps} steps")
        self.reference_sigma = None if sigma is None else sigma.detach().double().cpu()
        self.reference_dt = float(dt)

    @classmethod
    def from_config(
        cls,
        cfg: dict[str, Any],
        num_steps: int,
        actor_grid: BEVGrid,
        scene_grid: BEVGrid,
        match_radius: float,
        min_points: int,
    ) -> PnPMetrics:
        """From the config's ``metrics`` block (every key of ``METRIC_DEFAULTS`` present; the
        figure keys are ignored). ``max_recall_min_prob`` and ``occupancy_radius`` may be absent
        or None (a checkpoint saved before they existed): this class's defaults then."""
        keys = ("recall_point", "calibration_bins", "ap_bins", "min_rmse_top_m")
        optional = {
            k: float(cfg[k])
            for k in ("max_recall_min_prob", "occupancy_radius")
            if cfg.get(k) is not None
        }
        return cls(
            num_steps,
            actor_grid,
            scene_grid,
            match_radius=match_radius,
            min_points=min_points,
            ap_thresholds=tuple(cfg["ap_thresholds"]),
            coverage_threshold=float(cfg["coverage_threshold"]),
            **optional,
            **{k: cfg[k] for k in keys},
        )

    def __getitem__(self, name: str) -> Metric:
        return self.parts[name]  # type: ignore[return-value]

    def values(self) -> Iterator[Metric]:
        """Every metric instance."""
        return iter(self.parts.values())  # type: ignore[arg-type]

    def reset(self) -> None:
        """Reset every metric (after an epoch's :meth:`compute`)."""
        for m in self.values():
            m.reset()

    # -- update ------------------------------------------------------------------------------
    def _match(self, det: DetectionsLike, batch: BatchLike, truths: Tensor | None = None) -> Tensor:
        return match_detections(det, batch, self.match_radius, truths)

    def update(
        self, batch: BatchLike, det_all: DetectionsLike, det: DetectionsLike, out: HeadOutput
    ) -> dict[str, Tensor]:
        """Update every metric with one batch: ``det_all`` every decoded detection (detection AP,
        the operating point), ``det`` those the head saw (at the operating point), ``out`` its
        output. Returns ``pmf (D, T, h, w)``, ``agg (B, T, Hs, Ws)`` (P_agg clamped to [0, 1]) and
        ``missed (N,)`` (the truths no detection of ``det`` matched), for the figures."""
        detectable = batch.gt_num_points >= self.min_points
        self["det"].update(
            det_all.boxes[:, :2],
            det_all.scores,
            det_all.batch_idx,
            batch.gt_boxes[:, :2],
            batch.batch_idx,
            gt_ignore=~detectable,
        )
        occupancy = batch.occupancy
        self["scene"].update(out.scene, occupancy)
        self["calib"].update(out.scene, occupancy)
        self["occupied"].update(occupancy.float().mean(), weight=occupancy.numel())
        self["frames"].update(float(batch.num_frames))
        pmf = out.motion.pmf()
        agg = out.p_agg.clamp(0.0, 1.0)
        self["agg"].update(agg, occupancy)
        self._update_motion(batch, det_all, det, out, pmf, detectable)
        missed = self._update_missed(batch, det, out.scene, agg, pmf)
        return {"pmf": pmf, "agg": agg, "missed": missed}

    def _update_motion(
        self,
        batch: BatchLike,
        det_all: DetectionsLike,
        det: DetectionsLike,
        out: HeadOutput,
        pmf: Tensor,
        detectable: Tensor,
    ) -> None:
        """The operating point and the motion metrics: true positives are detections matched to
        detectable truths (the positives of detection AP and of the recall point), futures taken
        into each detection's frame."""
        num_pos = int(detectable.sum())
        pos_idx = torch.nonzero(detectable)[:, 0]
        m_all = self._match(det_all, batch, pos_idx)
        self["op"].update(det_all.scores, m_all >= 0, num_pos)
        m = self._match(det, batch, pos_idx)
        gt_index = torch.where(m >= 0, pos_idx[m.clamp_min(0)] if pos_idx.numel() else m, -1)
        tp = gt_index >= 0
        truth = gt_index[tp]
        poses = det.boxes[:, :3]
        targets = world_to_actor(poses[tp], batch.gt_future[truth])
        valid = batch.gt_future_valid[truth]
        # the head's own NLL (the motion covers every detection: targets placed at the TP rows);
        # an off-grid truth scores the border cell in its direction (metrics.motion.cell_nll)
        nll = None
        if tp.any():
            full = targets.new_zeros(tp.shape[0], *targets.shape[1:])
            full[tp] = targets
            nll, inside = out.motion.nll(full)
            nll, inside = nll[tp], inside[tp]
            border = cell_nll(pmf[tp], targets, self.actor_grid).to(nll)
            self["motion"].update(torch.where(inside, nll, border), valid, ~inside)
        reference, reference_ok = self._reference(batch, poses[tp], truth)
        self["motion_at_recall"].update(
            det.scores,
            gt_index,
            pmf[tp],
            targets,
            valid,
            num_pos,
            nll=nll,
            reference=reference,
            reference_ok=reference_ok,
        )

    def _reference(
        self, batch: BatchLike, poses: Tensor, truth: Tensor
    ) -> tuple[Tensor | None, Tensor | None]:
        """The constant-velocity forecast ``(P, T, h, w)`` of the truths ``truth (P,)`` in the
        frames of the detections ``poses (P, 3)`` matched to them, started at the true t0
        position, and ``(P,)`` which have a finite velocity; ``(None, None)`` without a sigma or
        a batch velocity."""
        velocity = getattr(batch, "gt_velocity", None)
        if self.reference_sigma is None or velocity is None:
            return None, None
        v = velocity[truth].to(poses)
        ok = torch.isfinite(v).all(-1)
        v = torch.where(ok[:, None], v, 0.0)
        start = batch.gt_boxes[truth, :2].to(poses)
        origin = world_to_actor(poses, start[:, None])[:, 0]
        v_actor = world_to_actor(poses, (start + v)[:, None])[:, 0] - origin
        sigma = self.reference_sigma.to(poses)
        pmf = constant_velocity_pmf(
            v_actor, sigma, self.reference_dt, self.actor_grid, origin=origin
        )
        return pmf, ok

    def _update_missed(
        self, batch: BatchLike, det: DetectionsLike, scene: Tensor, agg: Tensor, pmf: Tensor
    ) -> Tensor:
        """Undetected occupancy, missed coverage, its AP and its unoccupied-ring control on the
        truths (seen by LiDAR or not) that no detection of ``det`` matched; returns that ``(N,)``
        mask."""
        missed = missed_truths(det, batch, self.match_radius)
        future, valid = batch.gt_future[missed], batch.gt_future_valid[missed]
        frame = batch.batch_idx[missed]
        occupancy, det_xy = batch.occupancy, det.boxes[:, :2]
        for name, probs in (("missed_scene", scene), ("missed_agg", agg)):
            p = probs.clamp(0.0, 1.0)
            self[name].update(p, future, valid, frame)
            self[f"{name}_ap"].update(p, occupancy, future, valid, frame)
            self[f"{name}_ring"].update(p, occupancy, future, valid, frame, det_xy, det.batch_idx)
        self["undetected"].update(pmf, det.boxes[:, :3], det.batch_idx, future, valid, frame)
        return missed

    # -- compute -----------------------------------------------------------------------------
    def compute(
        self, op_threshold: float, *, op_found: bool, motion_at_op: bool, curves: bool = True
    ) -> tuple[dict[str, float], dict[str, Any]]:
        """The flat scalars (docs/metrics.md, without a stage prefix) and the curves
        (``scene``/``agg``: PR curves per step, ``calibration``: reliability bins; ``curves=False``:
        an empty dict, for the scene bootstrap, which needs the scalars alone).

        ``op_threshold`` is the score the pass cut the head's detections at and ``op_found``
        whether it came from a validation recall point; ``motion_at_op`` (``operating_point =
        recall``) takes the motion metrics at ``op_threshold``, else at this split's own
        recall-point threshold."""
        v: dict[str, float] = {}
        for key, val in self["det"].compute().items():  # MLflow refuses "@" in names
            v[f"det_{key.replace('@', '_')}"] = float(val)
        drawn = self._occupancy(v, curves)
        self._operating_point(v, op_threshold, op_found)
        self._motion(v, op_threshold if motion_at_op else None)
        self._missed(v)
        return v, drawn

    def _occupancy(self, v: dict[str, float], want_curves: bool = True) -> dict[str, Any]:
        """Scene and P_agg AP, base rate and calibration into ``v``; returns the curves (empty
        unless ``want_curves``)."""
        results = {name: self[name].compute() for name in ("scene", "agg")}
        curves: dict[str, Any] = {}
        for name in ("scene", "agg") if want_curves else ():  # curves() is no compute():
            with self[name].sync_context():  # reduce its states explicitly (no-op without DDP)
                curves[name] = self[name].curves()
        for name, res in results.items():
            v[f"{name}_avg_map"] = float(res["avg_map"])
            v[f"{name}_final_map"] = float(res["final_map"])
            _per_step(v, f"{name}_ap", res["ap_per_step"])
            # share of occupied cells at p >= metrics.max_recall_min_prob, mean over steps
            v[f"{name}_max_recall"] = float(res["max_recall"])
        v["scene_base_rate"] = float(self["occupied"].compute())
        calib = self["calib"].compute()
        for key in ("ace", "mce", "ace_final", "mce_final"):
            v[f"scene_{key}"] = float(calib[key])
        if want_curves:
            curves["calibration"] = {
                k: calib[k] for k in ("bin_accuracy", "bin_confidence", "bin_count")
            }
        return curves

    def _operating_point(self, v: dict[str, float], applied: float, found: bool) -> None:
        """The threshold this pass applied, what it reached on this split, and the recall-point
        threshold of this split (on validation: the next pass's)."""
        v["op_threshold"] = applied
        v["op_found"] = float(found)
        at = self["op"].at(applied)
        v["op_recall"], v["op_precision"] = at["recall"], at["precision"]
        frames = float(self["frames"].compute())
        v["op_detections_per_frame"] = at["detections"] / frames if frames else math.nan
        op = self["op"].compute()
        v["det_recall_point_threshold"] = float(op["threshold"])
        v["det_max_recall"] = float(op["max_recall"])

    def _motion(self, v: dict[str, float], fixed_threshold: float | None) -> None:
        """Motion at the recall point (or at ``fixed_threshold``), over all true positives, and
        the undetected occupancy into ``v``."""
        motion_at_recall = self["motion_at_recall"]
        motion_at_recall.fixed_threshold = fixed_threshold
        mr = motion_at_recall.compute()
        self._motion_keys(v, mr, "", "motion")
        for key in ("threshold", "recall", "precision"):
            v[f"motion_{key}"] = float(mr[key])
        self._reference_keys(v, mr)
        all_tp = self["motion"].compute()
        v["motion_nll_all_tp"] = float(all_tp["nll"])
        v["motion_count_all_tp"] = float(all_tp["count"])
        v["motion_outside_all_tp"] = float(all_tp["outside"])
        v["motion_pairs_all_tp"] = float(all_tp["pairs"])
        v["motion_pairs_outside_all_tp"] = float(all_tp["outside_pairs"])
        und = self["undetected"].compute()
        v["undetected_occupancy"] = float(und["value"])
        v["undetected_occupancy_final"] = float(und["value_final"])
        _per_step(v, "undetected_occupancy", und["per_step"])
        v["undetected_count"] = float(und["count"])

    def _motion_keys(self, v: dict[str, float], mr: dict[str, Tensor], src: str, dst: str) -> None:
        """The means, ADE / FDE and pair counts of :class:`MotionAtRecall`'s ``src`` results
        (``""`` the model, ``"reference_"`` the reference) as ``dst_*`` keys into ``v``."""
        for key, name in (
            ("nll", "nll"),
            ("expected_rmse", "expected_rmse"),
            ("argmax_rmse", "argmax_rmse"),
            ("min_rmse", f"min_rmse_{self.top_m}"),
        ):
            v[f"{dst}_{name}"] = float(mr[f"{src}{key}"])
            v[f"{dst}_{name}_final"] = float(mr[f"{src}{key}_final"])
            _per_step(v, f"{dst}_{name}", mr[f"{src}{key}_per_step"])
        for key in ("ade_argmax", "fde_argmax", "ade_mean", "fde_mean"):
            v[f"{dst}_{key}"] = float(mr[f"{src}{key}"])
        if not src:  # the stationary forecast needs no pmf: the reference's pairs add nothing
            for key in ("ade_stationary", "fde_stationary"):
                v[f"{dst}_{key}"] = float(mr[key])
        for key in ("count", "outside"):  # true positives; per step: (actor, step) pairs
            v[f"{dst}_{key}"] = float(mr[f"{src}{key}"])
            v[f"{dst}_{key}_final"] = float(mr[f"{src}{key}_per_step"][-1])
            _per_step(v, f"{dst}_{key}", mr[f"{src}{key}_per_step"])
        v[f"{dst}_pairs"] = float(mr[f"{src}pairs"])
        v[f"{dst}_pairs_outside"] = float(mr[f"{src}outside_pairs"])

    def _reference_keys(self, v: dict[str, float], mr: dict[str, Tensor]) -> None:
        """``reference_cv_*``: the constant-velocity reference on the motion keys' pairs."""
        self._motion_keys(v, mr, "reference_", "reference_cv")
        v["reference_cv_excluded"] = float(mr["reference_excluded"])

    def _missed(self, v: dict[str, float]) -> None:
        """Scene output and P_agg coverage of the missed pedestrians, its unoccupied-ring control
        and the missed-pedestrian AP into ``v``."""
        for name in ("scene", "agg"):
            cov = self[f"missed_{name}"].compute()
            for key, out_key in (("mean_prob", "prob"), ("recall", "recall")):
                v[f"missed_{name}_{out_key}"] = float(cov[key])
                v[f"missed_{name}_{out_key}_final"] = float(cov[f"{key}_final"])
                _per_step(v, f"missed_{name}_{out_key}", cov[f"{key}_per_step"])
            ring = self[f"missed_{name}_ring"].compute()
            v[f"missed_{name}_prob_unoccupied"] = float(ring["mean_prob"])
            v[f"missed_{name}_prob_unoccupied_final"] = float(ring["mean_prob_final"])
            _per_step(v, f"missed_{name}_prob_unoccupied", ring["mean_prob_per_step"])
            ap = self[f"missed_{name}_ap"].compute()
            v[f"missed_{name}_ap"] = float(ap["avg_map"])
            v[f"missed_{name}_ap_final"] = float(ap["final_map"])
            _per_step(v, f"missed_{name}_ap", ap["ap_per_step"])
        # the pairs, pedestrians, rings and AP cells are the same for both outputs
        v["missed_pairs"] = float(cov["count"])
        v["missed_pedestrians"] = float(cov["num_missed"])
        v["missed_pairs_unoccupied"] = float(ring["count"])
        v["missed_ap_base_rate"] = float(ap["base_rate"])
