"""Evaluation metrics; every one is a torchmetrics ``Metric`` with DDP-reducible states.

:class:`~pedpnp.metrics.suite.PnPMetrics` holds all of one split and produces the
``metrics.json`` keys (docs/metrics.md).
"""

from pedpnp.metrics.calibration import OccupancyCalibration, calibration_errors
from pedpnp.metrics.coverage import MissedCoverage
from pedpnp.metrics.detection import DetectionAP, interpolated_average_precision
from pedpnp.metrics.matching import greedy_match
from pedpnp.metrics.missed import MissedOccupancyAP, MissedRingControl
from pedpnp.metrics.motion import MotionAtRecall, MotionNLL, motion_errors, recall_threshold
from pedpnp.metrics.occupancy import OccupancyAP, binned_average_precision
from pedpnp.metrics.operating_point import OperatingPoint
from pedpnp.metrics.suite import PnPMetrics
from pedpnp.metrics.undetected import UndetectedOccupancy, forecast_probability_at

__all__ = [
    "DetectionAP",
    "MissedCoverage",
    "MissedOccupancyAP",
    "MissedRingControl",
    "MotionAtRecall",
    "MotionNLL",
    "OccupancyAP",
    "OccupancyCalibration",
    "OperatingPoint",
    "PnPMetrics",
    "UndetectedOccupancy",
    "binned_average_precision",
    "calibration_errors",
    "forecast_probability_at",
    "greedy_match",
    "interpolated_average_precision",
    "motion_errors",
    "recall_threshold",
]
