"""Points to BEV occupancy voxels: height bins x sweeps stacked as channels (PIXOR / FaF style)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pedpnp.core.geometry import BEVGrid


@dataclass(frozen=True)
class Voxelizer:
    """Binary occupancy of ``(Z * S, H, W)`` voxels over ``grid``.

    Channel ``s * Z + z`` holds sweep ``s`` (0 = t0) and height bin ``z`` covering
    ``[z_min + z * z_res, z_min + (z + 1) * z_res)``. Points outside the grid, the height range or the
    sweep range are dropped.
    """

    grid: BEVGrid
    z_min: float
    z_max: float
    z_res: float
    num_sweeps: int

    def __post_init__(self) -> None:
        bins = (self.z_max - self.z_min) / self.z_res
        if self.z_max <= self.z_min or abs(bins - round(bins)) > 1e-6:
            raise ValueError(
                f"Voxelizer: height range [{self.z_min}, {self.z_max}) must be a positive whole "
                f"number of {self.z_res} m bins"
            )
        if self.num_sweeps < 1:
            raise ValueError(f"Voxelizer: num_sweeps must be >= 1, got {self.num_sweeps}")

    @property
    def num_z(self) -> int:
        return round((self.z_max - self.z_min) / self.z_res)

    @property
    def channels(self) -> int:
        return self.num_z * self.num_sweeps

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """``points (P, 4)`` x, y, z, sweep -> ``(Z*S, H, W)`` float32 occupancy in {0, 1}."""
        h, w = self.grid.shape
        out = np.zeros((self.channels, h, w), np.float32)
        if points.shape[0] == 0:
            return out
        rc = self.grid.pixel_index(points[:, :2])
        zb = np.floor((points[:, 2] - self.z_min) / self.z_res).astype(np.int64)
        sw = points[:, 3].astype(np.int64)
        keep = (rc[:, 0] >= 0) & (rc[:, 0] < h) & (rc[:, 1] >= 0) & (rc[:, 1] < w)
        keep &= (zb >= 0) & (zb < self.num_z) & (sw >= 0) & (sw < self.num_sweeps)
        ch = sw[keep] * self.num_z + zb[keep]
        out[ch, rc[keep, 0], rc[keep, 1]] = 1.0
        return out
