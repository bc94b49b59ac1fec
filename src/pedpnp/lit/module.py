"""The LightningModule: backbone + detector + a prediction head, the four losses, the metrics.

Training: the detector learns from anchor targets; the prediction head runs on ground-truth boxes or
on the model's own detections (per frame, by the curriculum). Detections are matched to ground truth
within ``match_radius`` to get motion targets; unmatched detections stay in the head's input (they
are graph nodes for SA-GNN) but carry no motion loss. Validation and test use detections only: the
model never reads a ``gt_*`` field to make its predictions there.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import lightning as L
import torch
from torch import Tensor, nn
from torchmetrics import MeanMetric

from pedpnp.data.types import Batch
from pedpnp.geometry import BEVGrid
from pedpnp.lit.curriculum import Curriculum
from pedpnp.losses import (
    LossWeights,
    detection_class_loss,
    detection_reg_loss,
    motion_nll_loss,
    scene_occupancy_loss,
)
from pedpnp.metrics import DetectionAP, MotionNLL, OccupancyAP, greedy_match
from pedpnp.models.detection import DetectionHeader, Detections, decode, encode_targets
from pedpnp.models.heads.categorical import HeadOutput


class PnPModule(L.LightningModule):
    """Joint perception and prediction.

    Args:
        backbone: called as ``backbone(lidar_channels=, map_channels=)`` -> a module with
            ``out_channels`` and ``stride`` (see :class:`~pedpnp.models.backbone.TwoStreamBackbone`).
        head: called as ``head(in_channels=, scene_grid=, actor_grid=, num_steps=)``.
        input_grid: the LiDAR/map grid; the scene grid is it down-sampled by the backbone stride.
        actor_grid: the RoI grid in the actor frame.
        detection: ``pos_radius``, ``min_points`` (pedestrians with fewer LiDAR points are not
            detection targets and not counted by detection AP), ``score_threshold``,
            ``nms_radius``, ``max_detections``, ``pre_nms_top_k``, ``box_size``, ``header_width``.
        match_radius: centre distance for detection-to-truth matching (motion targets, metrics).
    """

    def __init__(
        self,
        backbone: Callable[..., nn.Module],
        head: Callable[..., nn.Module],
        input_grid: BEVGrid,
        actor_grid: BEVGrid,
        lidar_channels: int,
        map_channels: int,
        num_steps: int,
        detection: dict[str, Any],
        loss: LossWeights,
        curriculum: Curriculum,
        lr: float = 1e-3,
        match_radius: float = 0.5,
        hard_negative_ratio: float = 3.0,
        ap_thresholds: tuple[float, ...] = (0.5,),
    ) -> None:
        super().__init__()
        self.backbone = backbone(lidar_channels=lidar_channels, map_channels=map_channels)
        self.scene_grid = input_grid.scaled(self.backbone.stride)
        self.input_grid, self.actor_grid = input_grid, actor_grid
        self.det_cfg = dict(detection)
        self.detector = DetectionHeader(
            self.backbone.out_channels, self.det_cfg.pop("header_width", 128)
        )
        self.head = head(
            in_channels=self.backbone.out_channels,
            scene_grid=self.scene_grid,
            actor_grid=actor_grid,
            num_steps=num_steps,
        )
        self.weights, self.curriculum = loss, curriculum
        self.lr, self.match_radius, self.hn_ratio = lr, match_radius, hard_negative_ratio
        self.num_steps = num_steps
        self.metrics = nn.ModuleDict(
            {
                stage: nn.ModuleDict(
                    {
                        "det": DetectionAP(thresholds=tuple(ap_thresholds)),
                        "scene": OccupancyAP(num_steps=num_steps),
                        "motion": MotionNLL(num_steps=num_steps),
                        # share of occupied pixels: the AP of an uninformed predictor
                        "occupied": MeanMetric(),
                    }
                )
                for stage in ("val", "test")
            }
        )

    # -- inference ---------------------------------------------------------------------------
    def detect(self, scores: Tensor, offsets: Tensor) -> Detections:
        """Decode the detector's maps into NMS-ed boxes (see :func:`decode`)."""
        cfg = self.det_cfg
        return decode(
            scores,
            offsets,
            self.scene_grid,
            box_size=tuple(cfg.get("box_size", (0.6, 0.6))),
            score_threshold=cfg.get("score_threshold", 0.05),
            pre_nms_top_k=cfg.get("pre_nms_top_k", 256),
            nms_radius=cfg.get("nms_radius", 0.3),
            max_detections=cfg.get("max_detections", 64),
        )

    def forward(self, lidar: Tensor, map_raster: Tensor) -> tuple[Detections, HeadOutput]:
        """Detections and forecasts from sensor data alone (the evaluation path)."""
        context = self.backbone(lidar, map_raster)
        scores, offsets = self.detector(context)
        det = self.detect(scores, offsets)
        return det, self.head(context, det.boxes, det.batch_idx)

    # -- training ----------------------------------------------------------------------------
    def _detectable(self, batch: Batch) -> Tensor:
        return batch.gt_num_points >= self.det_cfg.get("min_points", 1)

    def _match(self, det: Detections, batch: Batch) -> Tensor:
        """``(D,)`` index of the matched truth of each detection, -1 when unmatched."""
        return greedy_match(
            det.boxes[:, :2],
            det.scores,
            det.batch_idx,
            batch.gt_boxes[:, :2],
            batch.batch_idx,
            self.match_radius,
        )

    def training_step(self, batch: Batch, batch_idx: int) -> Tensor:
        b = batch.num_frames
        context = self.backbone(batch.lidar, batch.map)
        scores, offsets = self.detector(context)
        targets = encode_targets(
            batch.gt_boxes,
            batch.batch_idx,
            self._detectable(batch),
            self.scene_grid,
            b,
            pos_radius=self.det_cfg.get("pos_radius", 0.75),
        )
        terms = {
            "class": detection_class_loss(scores, targets.labels, self.hn_ratio),
            "reg": detection_reg_loss(offsets, targets.offsets, targets.labels),
        }
        boxes, frame_of, future, valid = self._training_boxes(batch, scores, offsets)
        out = self.head(context, boxes, frame_of)
        nll, inside = out.motion.nll_world(future, boxes[:, :3])
        terms["pred"] = motion_nll_loss(nll, valid & inside)
        terms["scene"] = scene_occupancy_loss(out.scene, batch.occupancy, self.hn_ratio)
        loss = self.weights.total(terms)
        self.log_dict({f"train/loss_{k}": v.detach() for k, v in terms.items()}, batch_size=b)
        self.log("train/loss", loss.detach(), prog_bar=True, batch_size=b)
        self.log("train/gt_share", self.curriculum.gt_share(self.global_step), batch_size=b)
        return loss

    def _training_boxes(
        self, batch: Batch, scores: Tensor, offsets: Tensor
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Boxes for the prediction head per the curriculum, with their motion targets.

        Returns ``boxes (N', 5)``, ``batch_idx (N',)``, ``future (N', T, 2)``, ``valid (N', T)``.
        """
        use_gt = self.curriculum.draw(self.global_step, batch.num_frames).to(scores.device)
        gt_keep = use_gt[batch.batch_idx]
        boxes, frames = [batch.gt_boxes[gt_keep]], [batch.batch_idx[gt_keep]]
        futures, valids = [batch.gt_future[gt_keep]], [batch.gt_future_valid[gt_keep]]
        if not use_gt.all():
            with torch.no_grad():
                det = self.detect(scores.detach(), offsets.detach())
            keep = ~use_gt[det.batch_idx]
            det = Detections(det.boxes[keep], det.scores[keep], det.batch_idx[keep])
            match = self._match(det, batch)
            matched = match >= 0
            safe = match.clamp_min(0)
            boxes.append(det.boxes)
            frames.append(det.batch_idx)
            futures.append(batch.gt_future[safe])
            valids.append(batch.gt_future_valid[safe] & matched[:, None])
        return torch.cat(boxes), torch.cat(frames), torch.cat(futures), torch.cat(valids)

    # -- evaluation --------------------------------------------------------------------------
    def _eval_step(self, batch: Batch, stage: str) -> None:
        det, out = self(batch.lidar, batch.map)
        metrics = self.metrics[stage]
        metrics["det"].update(
            det.boxes[:, :2],
            det.scores,
            det.batch_idx,
            batch.gt_boxes[:, :2],
            batch.batch_idx,
            gt_ignore=~self._detectable(batch),
        )
        metrics["scene"].update(out.scene, batch.occupancy)
        metrics["occupied"].update(batch.occupancy.float().mean(), weight=batch.occupancy.numel())
        match = self._match(det, batch)
        tp = match >= 0
        if tp.any():
            nll, inside = out.motion.nll_world(batch.gt_future[match[tp]], det.boxes[tp, :3])
            metrics["motion"].update(nll, batch.gt_future_valid[match[tp]] & inside)

    def validation_step(self, batch: Batch, batch_idx: int) -> None:
        self._eval_step(batch, "val")

    def test_step(self, batch: Batch, batch_idx: int) -> None:
        self._eval_step(batch, "test")

    def _log_epoch(self, stage: str) -> None:
        metrics = self.metrics[stage]
        values: dict[str, Tensor] = {}
        for key, val in metrics["det"].compute().items():  # MLflow refuses "@" in names
            values[f"{stage}/det_{key.replace('@', '_')}"] = val
        scene = metrics["scene"].compute()
        values[f"{stage}/scene_avg_map"] = scene["avg_map"]
        values[f"{stage}/scene_final_map"] = scene["final_map"]
        values[f"{stage}/scene_base_rate"] = metrics["occupied"].compute()
        motion = metrics["motion"].compute()
        values[f"{stage}/motion_nll"] = motion["nll"]
        values[f"{stage}/motion_nll_final"] = motion["nll_final"]
        values[f"{stage}/motion_count"] = torch.as_tensor(motion["count"], dtype=torch.float32)
        self.log_dict({k: torch.as_tensor(v, dtype=torch.float32) for k, v in values.items()})
        for m in metrics.values():
            m.reset()

    def on_validation_epoch_end(self) -> None:
        self._log_epoch("val")

    def on_test_epoch_end(self) -> None:
        self._log_epoch("test")

    def configure_optimizers(self) -> torch.optim.Optimizer:
        return torch.optim.Adam(self.parameters(), lr=self.lr)
