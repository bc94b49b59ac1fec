"""The whole perception-and-prediction network as one plain ``nn.Module``, without Lightning.

:class:`PnPNet` is backbone -> detection header -> decode + distance NMS -> the operating-point
cut -> motion/occupancy head. Training (losses, curriculum, metrics, logging) lives in
:class:`~pedpnp.training.module.PnPModule`, which holds one as ``net``.

Operating point: the buffer ``op_threshold`` holds the score at which the detector reached the
desired recall on the last validation pass (NaN: none found yet). With
``detection.operating_point = recall`` the head sees only detections at or above it (and never
below ``detection.score_threshold``); with ``fixed`` every detection at or above
``detection.score_threshold``.

Backbone and head are given as Hydra-style nodes (``{"_target_": "pkg.mod.Class", **kwargs}``,
other ``_``-keys ignored) or as callables; either is called with the keyword arguments the
network supplies (see :class:`PnPNet`).
"""

from __future__ import annotations

import importlib
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from pedpnp.core.geometry import BEVGrid
from pedpnp.data.types import Batch
from pedpnp.models.detection import DetectionConfig, DetectionHeader, Detections, decode
from pedpnp.models.motion.categorical import HeadOutput

Spec = Mapping[str, Any] | Callable[..., nn.Module]


def locate(path: str) -> Any:
    """The object at the dotted import ``path`` (``"pkg.module.Name"``)."""
    module_name, _, name = path.rpartition(".")
    if not module_name:
        raise ValueError(f"_target_ {path!r} is no dotted path")
    try:
        return getattr(importlib.import_module(module_name), name)
    except (ImportError, AttributeError) as err:
        raise ImportError(f"_target_ {path!r} cannot be imported: {err}") from err


def build_module(spec: Spec, **kwargs: Any) -> nn.Module:
    """Call ``spec`` (a callable, or a node with ``_target_``) with its own keys and ``kwargs``."""
    if callable(spec):
        return spec(**kwargs)
    if "_target_" not in spec:
        raise ValueError(f"module spec without _target_: keys {sorted(spec)}")
    own = {k: v for k, v in spec.items() if not k.startswith("_")}
    return locate(str(spec["_target_"]))(**own, **kwargs)


@dataclass
class Prediction:
    """One batch through :class:`PnPNet`: ``detections_all`` every decoded detection (what
    detection AP and the operating point are scored on), ``detections`` those at the operating
    point (the head's input), ``output`` the head's forecasts for ``detections``, ``logits`` the
    detection header's score logits ``(B, Hs, Ws)`` before decoding (what the operating point
    cuts; :mod:`pedpnp.models.evidence` reads what it drops)."""

    detections_all: Detections
    detections: Detections
    output: HeadOutput
    logits: Tensor | None = None


class PnPNet(nn.Module):
    """Backbone, detection header, decoding with the operating-point cut, and the head.

    Args:
        backbone: node or callable, called as ``(lidar_channels=, map_channels=)`` -> a module
            with ``out_channels`` and ``stride`` (e.g.
            :class:`~pedpnp.models.backbone.TwoStreamBackbone`).
        head: node or callable, called as ``(in_channels=, scene_grid=, actor_grid=,
            num_steps=, scene_grad=)`` -> a module ``(context, boxes, batch_idx) -> HeadOutput``.
        input_grid: the LiDAR/map grid; the scene grid is it down-sampled by the backbone stride.
        actor_grid: the RoI grid in the actor frame.
        lidar_channels, map_channels: input channels of the two streams.
        num_steps: future steps T.
        detection: :class:`~pedpnp.models.detection.DetectionConfig` or its keys.
        scene_grad: whether the scene loss trains the actor forecasts through ``P_agg``
            (``loss.scene_grad_to_actors``; the same rule for every head).
    """

    def __init__(
        self,
        backbone: Spec,
        head: Spec,
        input_grid: BEVGrid,
        actor_grid: BEVGrid,
        lidar_channels: int,
        map_channels: int,
        num_steps: int,
        detection: DetectionConfig | Mapping[str, Any] | None = None,
        scene_grad: bool = False,
    ) -> None:
        super().__init__()
        if not isinstance(detection, DetectionConfig):
            detection = DetectionConfig(**(detection or {}))
        self.detection = detection
        self.input_grid, self.actor_grid = input_grid, actor_grid
        self.lidar_channels, self.map_channels = int(lidar_channels), int(map_channels)
        self.num_steps = int(num_steps)
        # construction order (backbone, detector, head) fixes the seeded initialisation
        self.backbone = build_module(
            backbone, lidar_channels=self.lidar_channels, map_channels=self.map_channels
        )
        self.scene_grid = input_grid.scaled(self.backbone.stride)
        # the recall-point score found on the last validation pass; NaN: none found yet
        self.register_buffer("op_threshold", torch.tensor(math.nan))
        self.detector = DetectionHeader(self.backbone.out_channels, detection.header_width)
        self.head = build_module(
            head,
            in_channels=self.backbone.out_channels,
            scene_grid=self.scene_grid,
            actor_grid=actor_grid,
            num_steps=self.num_steps,
            scene_grad=bool(scene_grad),
        )

    @property
    def operating_point(self) -> str:
        """``recall`` or ``fixed`` (``detection.operating_point``)."""
        return self.detection.operating_point

    def detect(self, scores: Tensor, offsets: Tensor) -> Detections:
        """Decode logits ``(B, Hs, Ws)`` and offsets ``(B, 4, Hs, Ws)`` into NMS-ed boxes."""
        d = self.detection
        return decode(
            scores,
            offsets,
            self.scene_grid,
            box_size=d.box_size,
            score_threshold=d.score_threshold,
            pre_nms_top_k=d.pre_nms_top_k,
            nms_radius=d.nms_radius,
            max_detections=d.max_detections,
        )

    def operating_threshold(self) -> float:
        """The score below which detections are dropped before the head: the recall-point
        threshold of the last validation pass, else ``detection.score_threshold`` (keep all)."""
        lowest = float(self.detection.score_threshold)
        tau = float(self.op_threshold)
        if self.operating_point == "fixed" or math.isnan(tau):
            return lowest
        return max(tau, lowest)

    @staticmethod
    def cut(det: Detections, threshold: float) -> Detections:
        """The detections scoring at least ``threshold``."""
        keep = det.scores >= threshold
        if bool(keep.all()):
            return det
        return Detections(det.boxes[keep], det.scores[keep], det.batch_idx[keep])

    def forward(self, lidar: Tensor, map_raster: Tensor) -> Prediction:
        """``lidar (B, Z*S, H, W)``, ``map (B, M, H, W)`` -> :class:`Prediction` (sensor data only)."""
        context = self.backbone(lidar, map_raster)
        scores, offsets = self.detector(context)
        det_all = self.detect(scores, offsets)
        det = self.cut(det_all, self.operating_threshold())
        return Prediction(det_all, det, self.head(context, det.boxes, det.batch_idx), scores)

    def predict(self, batch: Batch) -> Prediction:
        """Run a :class:`~pedpnp.data.types.Batch`; reads no ``gt_*`` field."""
        return self(batch.lidar, batch.map)
