"""The LightningModule: :class:`~pedpnp.models.pnp.PnPNet` (backbone + detector + a prediction
head, as ``self.net``), the four losses, the curriculum, the metrics.

Training: the detector learns from anchor targets; the prediction head runs on ground-truth boxes or
on the model's own detections (per frame, by the curriculum). Detections are matched to ground truth
within ``match_radius`` to get motion targets; unmatched detections stay in the head's input (they
are graph nodes for SA-GNN) but carry no motion loss. Validation and test use detections only: the
model never reads a ``gt_*`` field to make its predictions there.

Operating point (``detection.operating_point``; the paper's "detection threshold given by the
desired common recall"): with ``recall`` (the default), each validation pass finds the score at
which the detector reaches ``metrics.recall_point`` of the detectable pedestrians and stores it in
the network's buffer ``op_threshold`` (``net.op_threshold``, saved with every checkpoint). Every later pass, training's detection
frames included, and the test of that checkpoint keep only the detections at or above it: the
head's boxes, the graph, P_agg, the baselines' scene occupancy and every motion and
undetected-occupancy metric see the cut set; detection AP is scored on all detections (its PR curve
is what the threshold is read from). A validation pass uses the threshold of the previous one, so
the first pass of a run, and any run in which the recall point was never reached, keeps every
detection at or above ``detection.score_threshold`` (a warning says so once; ``op_found`` = 0 in
the metrics). ``fixed`` is the earlier protocol: every detection at or above
``detection.score_threshold`` feeds everything, and the motion metrics take their own recall-point
threshold on the evaluated split.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any

import lightning as L
import torch
from torch import Tensor, nn

from pedpnp.core.amp import full_precision
from pedpnp.core.geometry import BEVGrid
from pedpnp.data.types import Batch
from pedpnp.metrics import PnPMetrics
from pedpnp.metrics.reference import fit_cv_sigma
from pedpnp.metrics.suite import match_detections
from pedpnp.models.detection import DetectionConfig, Detections, encode_targets
from pedpnp.models.motion.categorical import CategoricalMotion, HeadOutput
from pedpnp.models.pnp import PnPNet
from pedpnp.training.callbacks import NonFiniteLossError
from pedpnp.training.curriculum import Curriculum
from pedpnp.training.losses import (
    REDUCTIONS,
    LossWeights,
    detection_class_loss,
    detection_reg_loss,
    grid_border_future,
    motion_nll_loss,
    scene_occupancy_loss,
)
from pedpnp.training.optim import make_optimizer, make_scheduler

log = logging.getLogger(__name__)
NAN_POLICIES = ("stop", "skip")
#: ``nan_policy=skip`` stops after this many skipped steps in a row (the weights do not recover).
MAX_CONSECUTIVE_SKIPS = 10

METRIC_DEFAULTS: dict[str, Any] = {
    "ap_thresholds": (0.3, 0.5),  # detection AP centre distances (m)
    "recall_point": 0.7,  # detection recall at which motion metrics are taken
    "calibration_bins": 10,  # equal-width reliability bins
    "ap_bins": 10000,  # score histogram bins of the scene AP (within 1e-3 of exact)
    "min_rmse_top_m": 25,  # M of min_rmse@M
    "figures_every_n_epochs": 0,  # N > 0 every N val epochs; 0 last epoch only; < 0 never
    "num_panels": 2,  # qualitative BEV frames kept per figure epoch
    "dt": None,  # seconds per step, for figure labels (None: steps)
    "coverage_threshold": 0.5,  # missed-pedestrian coverage: a cell counts at this probability
    "max_recall_min_prob": 0.01,  # scene/agg_max_recall: an occupied cell counts from here
    "occupancy_radius": None,  # the target's disc radius (m; None: the data's default, 0.3)
}


def _fields(node: dict[str, Any]) -> dict[str, Any]:
    """A config node's keyword arguments: without Hydra's ``_target_``-style keys."""
    return {k: v for k, v in dict(node).items() if not k.startswith("_")}


class PnPModule(L.LightningModule):
    """Joint perception and prediction: :class:`~pedpnp.models.pnp.PnPNet` (``self.net``) plus
    training (losses, curriculum, NaN policy) and evaluation (metrics).

    Every argument is a plain config value (dicts, numbers, strings), saved as hyper-parameters,
    so ``PnPModule.load_from_checkpoint(path)`` rebuilds the module from the checkpoint alone.

    Args:
        backbone: the config's ``backbone`` node (``_target_`` and keyword args), called as
            ``(lidar_channels=, map_channels=)``; see :class:`~pedpnp.models.pnp.PnPNet`.
        model: the config's ``model`` node (the head), called as ``(in_channels=, scene_grid=,
            actor_grid=, num_steps=)``.
        input_grid: the LiDAR/map grid as :class:`~pedpnp.core.geometry.BEVGrid` fields
            (``x_min``, ``x_max``, ``y_min``, ``y_max``, ``resolution``).
        actor_grid: the RoI grid in the actor frame, as ``BEVGrid`` fields.
        lidar_channels, map_channels, num_steps: the data's channels and future steps T.
        detection: the config's ``detection`` block (:class:`~pedpnp.models.detection.DetectionConfig`;
            ``operating_point`` ``recall`` | ``fixed``, see the module docstring).
        loss: the config's ``loss`` block: ``weights`` (:class:`~pedpnp.training.losses.LossWeights`
            fields), ``hard_negative_ratio``, ``reduction`` (``sum`` | ``mean``, see
            :mod:`pedpnp.training.losses`).
        curriculum: :class:`~pedpnp.training.curriculum.Curriculum` fields (``_``-keys ignored).
        lr: Adam's learning rate.
        match_radius: centre distance for detection-to-truth matching (motion targets, metrics).
        metrics: the config's ``metrics`` block (see :data:`METRIC_DEFAULTS`).
        nan_policy: what a NaN or infinite loss term, or network output, does: ``stop`` raises
            :class:`~pedpnp.training.callbacks.NonFiniteLossError` naming the term (or output)
            and the global step (before any update, so the weights are those before that step;
            outputs are checked before the losses, some of which refuse NaN); ``skip`` drops that
            step's update with a warning and counts it in ``train/skipped_steps``, but stops as
            ``stop`` does once the weights are the cause (NaN/Inf weights, NaN/Inf outputs of
            finite inputs, or :data:`MAX_CONSECUTIVE_SKIPS` skips in a row): skipped steps leave
            the weights as they are, so such a run never recovers.
        seed: the training seed (kept so that evaluation reseeds test batches as training did).

    Evaluation (val and test) logs the flat keys of :meth:`summary` under ``{stage}/`` and keeps
    the last results in ``self.results[stage]`` (scalars, curves) for :mod:`pedpnp.evaluate`; each
    evaluation step returns what the qualitative panels draw, which
    :class:`~pedpnp.training.callbacks.FigureLogger` keeps and renders into MLflow.
    """

    def __init__(
        self,
        backbone: dict[str, Any],
        model: dict[str, Any],
        input_grid: dict[str, float],
        actor_grid: dict[str, float],
        lidar_channels: int,
        map_channels: int,
        num_steps: int,
        detection: dict[str, Any],
        loss: dict[str, Any],
        curriculum: dict[str, Any],
        lr: float = 1e-3,
        match_radius: float = 0.5,
        metrics: dict[str, Any] | None = None,
        nan_policy: str = "stop",
        seed: int = 0,
        optim: dict[str, Any] | None = None,
        scheduler: dict[str, Any] | None = None,
    ) -> None:
        super().__init__()
        self.save_hyperparameters(logger=False)  # the run's config is logged by pedpnp.train
        if nan_policy not in NAN_POLICIES:
            raise ValueError(f"nan_policy = {nan_policy!r}: allowed: {', '.join(NAN_POLICIES)}")
        loss = dict(loss)
        self.loss_reduction = str(loss.get("reduction", "mean"))
        if self.loss_reduction not in REDUCTIONS:
            raise ValueError(
                f"loss.reduction = {self.loss_reduction!r}: allowed: {', '.join(REDUCTIONS)}"
            )
        self.nan_policy = nan_policy
        self.skipped_steps = 0
        self._skips_in_a_row = 0
        self.seed = int(seed)
        self.scene_grad = bool(loss.get("scene_grad_to_actors", False))
        # checkpoints written before loss.scene_grad_to_actors held a per-baseline model.scene_grad
        model = {k: v for k, v in model.items() if k != "scene_grad"}
        self.net = PnPNet(
            backbone=backbone,
            head=model,
            input_grid=BEVGrid(**input_grid),
            actor_grid=BEVGrid(**actor_grid),
            lidar_channels=lidar_channels,
            map_channels=map_channels,
            num_steps=num_steps,
            detection=DetectionConfig(**detection),
            scene_grad=self.scene_grad,
        )
        #: whether the loaded checkpoint lacked ``op_threshold`` (see :meth:`on_load_checkpoint`)
        self.op_missing = False
        self._op_warned = False
        self.weights = LossWeights(**_fields(loss.get("weights", {})))
        self.curriculum = Curriculum(**_fields(curriculum))
        self.lr, self.match_radius = lr, match_radius
        #: the optimiser's other arguments (name, weight_decay, betas) and the schedule
        #: (:mod:`pedpnp.training.optim`); a checkpoint without them: fixed-rate Adam
        self.optim_cfg = {k: v for k, v in (optim or {}).items() if k != "lr"}
        self.scheduler_cfg = dict(scheduler) if scheduler else None
        make_optimizer([torch.zeros(1, requires_grad=True)], lr=lr, **self.optim_cfg)  # refuse now
        self.hn_ratio = float(loss.get("hard_negative_ratio", 3.0))
        self.num_steps = int(num_steps)
        cfg = {**METRIC_DEFAULTS, **(metrics or {})}
        cfg["ap_thresholds"] = tuple(cfg["ap_thresholds"])
        self.metric_cfg = cfg
        self.metrics = nn.ModuleDict(
            {
                stage: PnPMetrics.from_config(
                    cfg,
                    num_steps,
                    self.net.actor_grid,
                    self.net.scene_grid,
                    match_radius=match_radius,
                    min_points=self.net.detection.min_points,
                )
                for stage in ("val", "test")
            }
        )
        self.results: dict[str, dict[str, Any]] = {}
        #: the constant-velocity reference's sigma (T,), fitted on the training split at the first
        #: evaluation pass (:meth:`attach_reference`); not saved with the checkpoint
        self.cv_sigma: Tensor | None = None

    # -- the network -------------------------------------------------------------------------
    @property
    def input_grid(self) -> BEVGrid:
        return self.net.input_grid

    @property
    def scene_grid(self) -> BEVGrid:
        return self.net.scene_grid

    @property
    def actor_grid(self) -> BEVGrid:
        return self.net.actor_grid

    @property
    def operating_point(self) -> str:
        return self.net.operating_point

    @property
    def op_threshold(self) -> Tensor:
        """The network's operating-point buffer (a 0-dim tensor, NaN: none found)."""
        return self.net.op_threshold

    def operating_threshold(self) -> float:
        """See :meth:`PnPNet.operating_threshold <pedpnp.models.pnp.PnPNet.operating_threshold>`."""
        return self.net.operating_threshold()

    def forward(self, lidar: Tensor, map_raster: Tensor) -> tuple[Detections, HeadOutput]:
        """Detections at the operating point and their forecasts, from sensor data alone."""
        pred = self.net(lidar, map_raster)
        return pred.detections, pred.output

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """A checkpoint without ``net.op_threshold`` (written before the buffer existed) loads with
        NaN there and sets :attr:`op_missing`; :mod:`pedpnp.evaluate` then finds it on validation."""
        state = checkpoint["state_dict"]
        self.op_missing = "net.op_threshold" not in state
        if self.op_missing:
            state["net.op_threshold"] = torch.tensor(math.nan)

    # -- training ----------------------------------------------------------------------------
    def on_fit_start(self) -> None:
        """Fit the scheduled-sampling lengths to this run (``curriculum.fit_fraction``)."""
        total = int(self.trainer.estimated_stepping_batches)
        fitted = self.curriculum.fitted(total)
        if fitted is not self.curriculum:
            log.info(
                "curriculum fitted to %d steps: 100 %% ground truth for %d steps, then -%g every "
                "%d; detections only from step %d",
                total,
                fitted.warmup_steps,
                fitted.drop,
                fitted.step_every,
                fitted.floor_step,
            )
        self.curriculum = fitted

    def _detectable(self, batch: Batch) -> Tensor:
        return batch.gt_num_points >= self.net.detection.min_points

    def _match(self, det: Detections, batch: Batch, truths: Tensor | None = None) -> Tensor:
        """``(D,)`` index of each detection's matched truth, -1 when unmatched."""
        return match_detections(det, batch, self.match_radius, truths)

    def training_step(self, batch: Batch, batch_idx: int) -> Tensor | None:
        """The weighted loss of one batch; ``None`` (no update) for a non-finite loss under
        ``nan_policy=skip``."""
        b = batch.num_frames
        net = self.net
        context = net.backbone(batch.lidar, batch.map)
        scores, offsets = net.detector(context)
        targets = encode_targets(
            batch.gt_boxes,
            batch.batch_idx,
            self._detectable(batch),
            self.scene_grid,
            b,
            pos_radius=net.detection.pos_radius,
        )
        red = self.loss_reduction
        terms = {
            "class": detection_class_loss(scores, targets.labels, self.hn_ratio, reduction=red),
            "reg": detection_reg_loss(offsets, targets.offsets, targets.labels, reduction=red),
        }
        boxes, frame_of, future, valid = self._training_boxes(batch, scores, offsets)
        out = net.head(context, boxes, frame_of)
        bad_output = self._first_nonfinite_output(scores, offsets, out)
        if bad_output is not None:
            return self._nonfinite(
                f"non-finite output: {bad_output} has NaN/Inf at global step {self.global_step} "
                f"(epoch {self.current_epoch}, batch {batch_idx}); the weights give NaN/Inf "
                "(learning rate too high?)",
                b,
                weights_ok=False,
                inputs=(batch.lidar, batch.map),
            )
        if isinstance(out.motion, CategoricalMotion):  # grid heads: off-grid -> border cell
            future, _ = grid_border_future(future, boxes[:, :3], out.motion.actor_grid)
        per_step, applies = out.motion.loss_world(future, boxes[:, :3])
        terms["pred"] = motion_nll_loss(per_step, valid & applies, b, reduction=red)
        terms["scene"] = scene_occupancy_loss(
            out.scene, batch.occupancy, self.hn_ratio, reduction=red
        )
        loss = self.weights.total(terms)
        bad = self._first_nonfinite({**terms, "total": loss})
        if bad is not None:
            name, value = bad
            return self._nonfinite(
                f"non-finite loss: term {name!r} = {value} at global step {self.global_step} "
                f"(epoch {self.current_epoch}, batch {batch_idx})",
                b,
            )
        self._skips_in_a_row = 0
        self.log_dict({f"train/loss_{k}": v.detach() for k, v in terms.items()}, batch_size=b)
        self.log("train/loss", loss.detach(), prog_bar=True, batch_size=b)
        self.log("train/gt_share", self.curriculum.gt_share(self.global_step), batch_size=b)
        return loss

    def _nonfinite(
        self, where: str, b: int, weights_ok: bool = True, inputs: tuple[Tensor, ...] = ()
    ) -> None:
        """Stop (raise :class:`NonFiniteLossError`) or, under ``nan_policy=skip``, skip the step.
        A skip stops too when the weights are the cause, since skipped steps leave them as they
        are: NaN/Inf weights, NaN/Inf outputs of finite ``inputs``, or too many skips in a row."""
        step = self.global_step
        if self.nan_policy == "stop":
            raise NonFiniteLossError(f"{where}; stopped (nan_policy=stop)", step, weights_ok)
        if not all(bool(torch.isfinite(p).all()) for p in self.parameters()):
            raise NonFiniteLossError(
                f"{where}; the weights are NaN/Inf and cannot recover; stopped (nan_policy=skip)",
                step,
                weights_ok=False,
            )
        if inputs and all(bool(torch.isfinite(x).all()) for x in inputs):
            raise NonFiniteLossError(
                f"{where}; the inputs are finite, so the weights are the cause and skipping "
                "cannot help; stopped (nan_policy=skip)",
                step,
                weights_ok=False,
            )
        self._skips_in_a_row += 1
        if self._skips_in_a_row >= MAX_CONSECUTIVE_SKIPS:
            raise NonFiniteLossError(
                f"{where}; {self._skips_in_a_row} steps in a row skipped, the weights do not "
                "recover; stopped (nan_policy=skip)",
                step,
                weights_ok=False,
            )
        self.skipped_steps += 1
        log.warning("%s; update skipped (nan_policy=skip)", where)
        self.log("train/skipped_steps", float(self.skipped_steps), batch_size=b)
        return None

    @staticmethod
    def _first_nonfinite_output(scores: Tensor, offsets: Tensor, out: HeadOutput) -> str | None:
        """The name of the first network output holding NaN/Inf (detector scores and offsets,
        scene occupancy, the motion distribution's tensors), else ``None``; one device sync."""
        outputs = {"detector scores": scores, "detector offsets": offsets, "scene": out.scene}
        for key, value in getattr(out.motion, "__dict__", {}).items():
            if isinstance(value, Tensor) and value.is_floating_point():
                outputs[f"motion {key}"] = value
        finite = torch.stack([torch.isfinite(v.detach()).all() for v in outputs.values()])
        if bool(finite.all()):
            return None
        return next(repr(k) for k, ok in zip(outputs, finite.tolist(), strict=True) if not ok)

    @staticmethod
    def _first_nonfinite(terms: dict[str, Tensor]) -> tuple[str, float] | None:
        """``(name, value)`` of the first NaN or infinite term, else ``None``."""
        values = torch.stack([v.detach().float().reshape(()) for v in terms.values()])
        if bool(torch.isfinite(values).all()):  # one device sync per step
            return None
        for name, v in zip(terms, values.tolist(), strict=True):
            if not math.isfinite(v):
                return name, v
        return None

    def _training_boxes(
        self, batch: Batch, scores: Tensor, offsets: Tensor
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Boxes for the prediction head per the curriculum, with their motion targets.

        Ground-truth frames feed the labelled pedestrians ``curriculum.gt_boxes`` selects;
        detection frames the model's detections at the operating point.
        Returns ``boxes (N', 5)``, ``batch_idx (N',)``, ``future (N', T, 2)``, ``valid (N', T)``.
        """
        use_gt = self.curriculum.draw(self.global_step, batch.num_frames).to(scores.device)
        gt_keep = use_gt[batch.batch_idx]
        if self.curriculum.gt_boxes == "detectable":
            gt_keep = gt_keep & self._detectable(batch)
        boxes, frames = [batch.gt_boxes[gt_keep]], [batch.batch_idx[gt_keep]]
        futures, valids = [batch.gt_future[gt_keep]], [batch.gt_future_valid[gt_keep]]
        if not use_gt.all():
            with torch.no_grad():
                det = self.net.detect(scores.detach(), offsets.detach())
            keep = ~use_gt[det.batch_idx] & (det.scores >= self.operating_threshold())
            det = Detections(det.boxes[keep], det.scores[keep], det.batch_idx[keep])
            match = self._match(det, batch)
            matched = match >= 0
            boxes.append(det.boxes)
            frames.append(det.batch_idx)
            if batch.gt_future.shape[0]:
                safe = match.clamp_min(0)
                futures.append(batch.gt_future[safe])
                valids.append(batch.gt_future_valid[safe] & matched[:, None])
            else:  # no truth in the batch: detections are graph nodes without motion targets
                futures.append(batch.gt_future.new_zeros(len(match), *batch.gt_future.shape[1:]))
                valids.append(matched.new_zeros(len(match), batch.gt_future_valid.shape[1]))
        return torch.cat(boxes), torch.cat(frames), torch.cat(futures), torch.cat(valids)

    # -- evaluation --------------------------------------------------------------------------
    def _eval_step(self, batch: Batch, stage: str) -> dict[str, Any]:
        pred = self.net.predict(batch)
        with full_precision(batch.lidar.device):  # the network may run in bf16, scoring does not
            return self._score(batch, pred.detections, pred.output, stage, pred.detections_all)

    def _score(
        self,
        batch: Batch,
        det: Detections,
        out: HeadOutput,
        stage: str,
        det_all: Detections | None = None,
    ) -> dict[str, Any]:
        """Update ``stage``'s :class:`~pedpnp.metrics.suite.PnPMetrics` with one batch: ``det``
        the detections at the operating point (the head's input), ``det_all`` every decoded
        detection (detection AP and the operating point; default ``det``). Returns what the
        qualitative panels draw (:class:`~pedpnp.training.callbacks.FigureLogger`):
        ``detections``, ``pmf (D, T, h, w)``, ``scene`` and ``agg (B, T, Hs, Ws)``, ``missed (N,)``
        the truths no kept detection matched.
        """
        det_all = det if det_all is None else det_all
        drawn = self.metrics[stage].update(batch, det_all, det, out)
        return {"detections": det, "scene": out.scene, **drawn}

    def validation_step(self, batch: Batch, batch_idx: int) -> dict[str, Any]:
        return self._eval_step(batch, "val")

    def test_step(self, batch: Batch, batch_idx: int) -> dict[str, Any]:
        return self._eval_step(batch, "test")

    def summary(self, stage: str, curves: bool = True) -> tuple[dict[str, float], dict[str, Any]]:
        """Compute every metric of ``stage``: flat scalars (the logged keys, without the stage
        prefix; schema: docs/metrics.md) and the curves for the figures (``curves=False``:
        none)."""
        recall = self.operating_point == "recall"
        return self.metrics[stage].compute(
            self.operating_threshold(),
            op_found=recall and not bool(self.op_threshold.isnan()),
            motion_at_op=recall,
            curves=curves,
        )

    def _log_epoch(self, stage: str) -> None:
        values, curves = self.summary(stage)
        self.log_dict(  # values are already reduced over DDP ranks (torchmetrics states), so
            # sync_dist only averages equal numbers; it keeps Lightning from warning per key
            {f"{stage}/{k}": torch.tensor(x, dtype=torch.float32) for k, x in values.items()},
            sync_dist=True,
        )
        self.results[stage] = {"scalars": values, "curves": curves}
        self.metrics[stage].reset()

    def on_validation_epoch_end(self) -> None:
        self._log_epoch("val")
        if self._trainer is None or not self._trainer.sanity_checking:
            self.update_operating_point(self.results["val"]["scalars"])

    def update_operating_point(self, val_scalars: dict[str, float]) -> None:
        """Store the recall-point threshold of a validation pass (``recall`` mode only); the next
        passes and the test of the checkpoint saved after it cut detections there."""
        if self.operating_point != "recall":
            return
        tau = val_scalars["det_recall_point_threshold"]
        self.net.op_threshold.fill_(tau)
        if math.isnan(tau) and not self._op_warned:
            self._op_warned = True
            log.warning(
                "operating point: the detector did not reach recall %.2f on validation (max "
                "recall %.3f); the next pass keeps every detection >= detection.score_threshold "
                "(%g) and reports op_found = 0",
                self.metric_cfg["recall_point"],
                val_scalars["det_max_recall"],
                self.net.detection.score_threshold,
            )

    def attach_reference(self, datamodule: Any) -> Tensor | None:
        """Fit the constant-velocity reference's sigma ``(T,)`` on ``datamodule``'s training split
        (its ``reference_fit_data``) and give it to every stage's metrics; returns it (None: the
        data has no velocity, the ``reference_cv_*`` keys stay NaN). Fitted once per module."""
        if getattr(self, "cv_sigma", None) is not None:
            return self.cv_sigma
        fit = getattr(datamodule, "reference_fit_data", None)
        data = fit("train") if fit is not None else None
        if data is None:
            return None
        dt = float(datamodule.spec.dt)
        self.cv_sigma = fit_cv_sigma(
            data["velocity"], data["start"], data["future"], data["valid"], dt
        )
        for stage in self.metrics.values():
            stage.set_reference(self.cv_sigma, dt)
        log.info("constant-velocity reference: sigma per step %s m (train split)",
                 [round(float(x), 3) for x in self.cv_sigma])  # fmt: skip
        return self.cv_sigma

    def _attach_from_trainer(self) -> None:
        trainer = self._trainer
        if trainer is not None and getattr(trainer, "datamodule", None) is not None:
            self.attach_reference(trainer.datamodule)

    def on_validation_start(self) -> None:
        self._attach_from_trainer()

    def on_test_start(self) -> None:
        self._attach_from_trainer()

    def on_test_epoch_end(self) -> None:
        self._log_epoch("test")

    def configure_optimizers(self) -> Any:
        """``optim`` over every parameter and, unless ``scheduler`` is ``none``, its schedule
        stepped once per optimiser step over the run's ``estimated_stepping_batches``."""
        optimizer = make_optimizer(self.parameters(), lr=self.lr, **self.optim_cfg)
        total = 0
        if self.scheduler_cfg and self.scheduler_cfg.get("name", "none") != "none":
            total = int(self.trainer.estimated_stepping_batches)
        schedule = make_scheduler(optimizer, self.scheduler_cfg, total)
        if schedule is None:
            return optimizer
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": schedule, "interval": "step"}}


def metrics_meta(
    module: PnPModule, ckpt: str, run_id: str | None, num_frames: int | None = None
) -> dict[str, Any]:
    """The meta fields of a test-split ``metrics.json`` (docs/metrics.md) for ``module``: what
    was evaluated (model class, the run's ``experiment`` / ``data`` / ``scale`` options when a
    Hydra app runs, the checkpoint file's sha256) and on what (split, frames, steps, dt), so
    that a report can refuse a file filed under the wrong row or mixed with other settings."""
    from pedpnp.core.io import file_sha256

    meta: dict[str, Any] = {"split": "test", "ckpt": ckpt, "run_id": run_id}
    path = Path(ckpt) if ckpt else None
    meta["ckpt_sha256"] = file_sha256(path) if path is not None and path.is_file() else None
    meta["model"] = str(module.hparams.get("model", {}).get("_target_", "")) or None
    meta |= _hydra_choices(("experiment", "data", "scale"))
    if num_frames is not None:
        meta["num_frames"] = num_frames
    meta["num_steps"] = module.num_steps
    meta["dt"] = module.metric_cfg.get("dt")
    meta["recall_point"] = module.metric_cfg["recall_point"]
    return meta


def _hydra_choices(groups: tuple[str, ...]) -> dict[str, str | None]:
    """``{group: option}`` the running Hydra app picked (None: not picked, or no Hydra app)."""
    try:
        from hydra.core.hydra_config import HydraConfig

        choices = HydraConfig.get().runtime.choices
    except (ImportError, ValueError):  # not under a Hydra app
        return dict.fromkeys(groups)
    return {g: (str(choices[g]) if choices.get(g) is not None else None) for g in groups}
