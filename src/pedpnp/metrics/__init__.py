"""Evaluation metrics; every one is a torchmetrics ``Metric`` with DDP-reducible states."""

from pedpnp.metrics.detection import DetectionAP, interpolated_average_precision
from pedpnp.metrics.matching import greedy_match
from pedpnp.metrics.motion import MotionNLL
from pedpnp.metrics.occupancy import OccupancyAP, binned_average_precision, exact_average_precision

__all__ = [
    "DetectionAP",
    "MotionNLL",
    "OccupancyAP",
    "binned_average_precision",
    "exact_average_precision",
    "greedy_match",
    "interpolated_average_precision",
]
