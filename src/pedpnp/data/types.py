"""The data contract: a :class:`Frame` per example, a :class:`Batch` per step (docs/design.md, "Data contract").

A frame is a scene at the prediction time t0 in the t0 ego frame. A batch stacks the dense fields
and concatenates the actors of all frames, with ``batch_idx`` naming each actor's frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np
import torch
from torch import Tensor

#: Per-actor behaviour bits in ``RawFrame.extras["behaviour"]`` (uint8): what the pedestrian is
#: doing at t0 (SimTown's crowd; the UCY replay sets only ``B_BEHIND_PARKED``) and, for the three
#: ``B_BEHIND_*`` bits, whether the 2D segment from the sensor to its centroid crosses the footprint
#: of a parked car / a moving car / a building.
B_CROSSING, B_JAYWALKING, B_GROUP, B_WAITING, B_STANDING = 1, 2, 4, 8, 16
B_BEHIND_PARKED, B_BEHIND_MOVING, B_BEHIND_BUILDING = 32, 64, 128
#: The bits by name (the dataset report's spelling).
BITS: dict[str, int] = {
    "crossing": B_CROSSING,
    "jaywalking": B_JAYWALKING,
    "in_group": B_GROUP,
    "waiting": B_WAITING,
    "standing": B_STANDING,
    "behind_parked": B_BEHIND_PARKED,
    "behind_moving": B_BEHIND_MOVING,
    "behind_building": B_BEHIND_BUILDING,
}
#: Any of the occlusion bits.
OCCLUDED = B_BEHIND_PARKED | B_BEHIND_MOVING | B_BEHIND_BUILDING
#: Occluder kinds in ``RawFrame.extras["occluders"][:, 6]``.
OCC_PARKED, OCC_MOVING = 1, 2


@dataclass
class RawFrame:
    """What a dataset source (SimTown, tracks, nuScenes) produces, before voxelization.

    Shapes: ``points (P, 4)`` x, y, z, sweep (0 = t0, k = k sweeps earlier), already compensated
    into the t0 ego frame; ``map (M, H, W)`` uint8 on the input grid; ``gt_boxes (N, 5)`` x, y,
    heading, length, width; ``gt_future (N, T, 2)``; ``gt_future_valid (N, T)``;
    ``gt_num_points (N,)``. ``extras`` holds optional source-specific arrays that models never
    read (SimTown: per-actor ``behaviour (N,)`` bits and ``track_id (N,)``, ``occluders (K, 7)``).
    ``gt_velocity (N, 2)`` (optional, m/s in the t0 ego frame): each pedestrian's labelled velocity
    at t0 from its past annotation, NaN where it has none; None when the source has no past. An
    oracle for the constant-velocity reference of the metrics, never a model input.
    """

    points: np.ndarray
    map: np.ndarray
    gt_boxes: np.ndarray
    gt_future: np.ndarray
    gt_future_valid: np.ndarray
    gt_num_points: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)
    extras: dict[str, np.ndarray] = field(default_factory=dict)
    gt_velocity: np.ndarray | None = None

    def validate(self, source: str = "frame") -> None:
        """Raise ``ValueError`` naming ``source`` and the field when a shape or dtype is off."""
        n = self.gt_boxes.shape[0]
        checks = [
            ("points", self.points.ndim == 2 and self.points.shape[1] == 4, "(P, 4)"),
            ("map", self.map.ndim == 3, "(M, H, W)"),
            ("gt_boxes", self.gt_boxes.ndim == 2 and self.gt_boxes.shape[1] == 5, "(N, 5)"),
            (
                "gt_future",
                self.gt_future.ndim == 3
                and self.gt_future.shape[0] == n
                and self.gt_future.shape[2] == 2,
                "(N, T, 2)",
            ),
            ("gt_future_valid", self.gt_future_valid.shape == self.gt_future.shape[:2], "(N, T)"),
            ("gt_num_points", self.gt_num_points.shape == (n,), "(N,)"),
        ]
        if self.gt_velocity is not None:
            checks.append(("gt_velocity", self.gt_velocity.shape == (n, 2), "(N, 2)"))
        for name, ok, want in checks:
            if not ok:
                got = getattr(self, name).shape
                raise ValueError(f"{source}: field {name!r} has shape {got}, expected {want}")
        for name in ("points", "gt_boxes", "gt_future"):
            if not np.isfinite(getattr(self, name)).all():
                raise ValueError(f"{source}: field {name!r} holds NaN or Inf")


@dataclass
class Frame:
    """One model-ready example: tensors exactly as the data contract of docs/design.md, without the batch dim.

    ``lidar (Z*S, H, W)``, ``map (M, H, W)``, ``occupancy (T, Hs, Ws)``; actor fields as in
    :class:`RawFrame` (``gt_velocity (N, 2)`` or None).
    """

    lidar: Tensor
    map: Tensor
    gt_boxes: Tensor
    gt_future: Tensor
    gt_future_valid: Tensor
    gt_num_points: Tensor
    occupancy: Tensor
    meta: dict[str, Any] = field(default_factory=dict)
    gt_velocity: Tensor | None = None


@dataclass
class Batch:
    """A collated batch. ``lidar (B, Z*S, H, W)``, ``map (B, M, H, W)``, ``occupancy (B, T, Hs, Ws)``,
    ``gt_boxes (N, 5)``, ``gt_future (N, T, 2)``, ``gt_future_valid (N, T)``, ``gt_num_points (N,)``,
    ``batch_idx (N,)``, ``meta`` a list of B dicts; ``gt_velocity (N, 2)`` (NaN rows for the actors
    without one) or None when no frame has it."""

    lidar: Tensor
    map: Tensor
    gt_boxes: Tensor
    gt_future: Tensor
    gt_future_valid: Tensor
    gt_num_points: Tensor
    batch_idx: Tensor
    occupancy: Tensor
    meta: list[dict[str, Any]]
    gt_velocity: Tensor | None = None

    @property
    def num_frames(self) -> int:
        return self.lidar.shape[0]

    def to(self, device: torch.device | str) -> Batch:
        """The batch with every tensor moved to ``device`` (Lightning calls this)."""
        moved = {
            f.name: getattr(self, f.name).to(device)
            if isinstance(getattr(self, f.name), Tensor)
            else getattr(self, f.name)
            for f in fields(self)
        }
        return Batch(**moved)


def collate(frames: list[Frame]) -> Batch:
    """Stack dense fields and concatenate actors across frames with a ``batch_idx``."""
    counts = [f.gt_boxes.shape[0] for f in frames]
    velocity = None
    if any(f.gt_velocity is not None for f in frames):
        velocity = torch.cat(
            [
                f.gt_velocity
                if f.gt_velocity is not None
                else torch.full((f.gt_boxes.shape[0], 2), float("nan"))
                for f in frames
            ]
        )
    return Batch(
        lidar=torch.stack([f.lidar for f in frames]),
        map=torch.stack([f.map for f in frames]),
        gt_boxes=torch.cat([f.gt_boxes for f in frames]),
        gt_future=torch.cat([f.gt_future for f in frames]),
        gt_future_valid=torch.cat([f.gt_future_valid for f in frames]),
        gt_num_points=torch.cat([f.gt_num_points for f in frames]),
        batch_idx=torch.repeat_interleave(
            torch.arange(len(frames)), torch.tensor(counts, dtype=torch.long)
        ),
        occupancy=torch.stack([f.occupancy for f in frames]),
        meta=[f.meta for f in frames],
        gt_velocity=velocity,
    )
