"""Datasets of model-ready :class:`Frame` s and the LightningDataModule over SimTown.

The cache lives in ``cache_dir/simtown/<config hash>/<split>/``: generated on first use (with a
progress bar), reused afterwards, and keyed by the simulator config so a changed config never reads
stale frames.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from pedpnp.data.types import Frame, RawFrame, collate
from pedpnp.data.voxelize import Voxelizer
from pedpnp.geometry import BEVGrid, rasterize_discs


class FrameDataset(Dataset):
    """Voxelizes raw frames and rasterises their scene-occupancy targets on access.

    ``occupancy`` is ``(T, H_s, W_s)`` over ``scene_grid``: a cell is 1 at step t when its centre lies
    within ``occupancy_radius`` of a labelled pedestrian's centroid, or holds the centroid (see
    :func:`~pedpnp.geometry.rasterize_discs`). Every labelled pedestrian counts, seen or not.
    """

    def __init__(
        self,
        frames: Sequence[RawFrame],
        voxelizer: Voxelizer,
        scene_grid: BEVGrid,
        occupancy_radius: float = 0.3,
    ) -> None:
        self.frames = list(frames)
        self.voxelizer, self.scene_grid = voxelizer, scene_grid
        self.occupancy_radius = occupancy_radius

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i: int) -> Frame:
        raw = self.frames[i]
        occupancy = rasterize_discs(
            raw.gt_future, raw.gt_future_valid, self.scene_grid, self.occupancy_radius
        )
        return Frame(
            lidar=torch.from_numpy(self.voxelizer(raw.points)),
            map=torch.from_numpy(raw.map.astype(np.float32)),
            gt_boxes=torch.from_numpy(raw.gt_boxes.astype(np.float32)),
            gt_future=torch.from_numpy(raw.gt_future.astype(np.float32)),
            gt_future_valid=torch.from_numpy(raw.gt_future_valid.astype(bool)),
            gt_num_points=torch.from_numpy(raw.gt_num_points.astype(np.int64)),
            occupancy=torch.from_numpy(occupancy),
            meta=raw.meta,
        )


class SimTownDataModule(L.LightningDataModule):
    """SimTown splits by scene seed: ``splits = {split: [first_seed, num_scenes]}``.

    ``sim`` holds :class:`~pedpnp.data.sim.SimConfig` fields; ``voxel`` holds ``z_min``, ``z_max``,
    ``z_res``; ``scene_stride`` is the backbone's down-sampling (the scene grid is the input grid
    at ``stride`` times its cell size).
    """

    def __init__(
        self,
        sim: dict[str, Any],
        voxel: dict[str, float],
        splits: dict[str, Sequence[int]],
        cache_dir: str = ".cache",
        scene_stride: int = 4,
        occupancy_radius: float = 0.3,
        batch_size: int = 2,
        num_workers: int = 0,
        generate_workers: int = 1,
    ) -> None:
        super().__init__()
        from pedpnp.data.sim import SimConfig, sim_config_hash

        self.sim_cfg = SimConfig(**dict(sim))
        self.input_grid = BEVGrid(
            self.sim_cfg.x_min,
            self.sim_cfg.x_max,
            self.sim_cfg.y_min,
            self.sim_cfg.y_max,
            self.sim_cfg.resolution,
        )
        self.scene_grid = self.input_grid.scaled(scene_stride)
        self.voxelizer = Voxelizer(self.input_grid, num_sweeps=self.sim_cfg.num_sweeps, **voxel)
        for name in splits:
            if name not in ("train", "val", "test"):
                raise ValueError(f"data.splits: unknown split {name!r}; allowed: train, val, test")
        self.splits = {k: (int(v[0]), int(v[1])) for k, v in splits.items()}
        self.root = Path(cache_dir) / "simtown" / sim_config_hash(self.sim_cfg)
        self.occupancy_radius = occupancy_radius
        self.batch_size, self.num_workers = batch_size, num_workers
        self.generate_workers = generate_workers
        self.datasets: dict[str, FrameDataset] = {}

    @property
    def num_steps(self) -> int:
        return round(self.sim_cfg.horizon / self.sim_cfg.dt)

    @property
    def map_channels(self) -> int:
        from pedpnp.data.sim import MAP_CHANNELS

        return len(MAP_CHANNELS)

    def seeds(self, split: str) -> list[int]:
        first, count = self.splits[split]
        return list(range(first, first + count))

    def prepare_data(self) -> None:
        """Generate missing scenes of every split (resumes an interrupted generation)."""
        from pedpnp.data.sim import write_split

        for split in self.splits:
            write_split(
                self.sim_cfg, self.root, split, self.seeds(split), workers=self.generate_workers
            )

    def load(self, split: str) -> FrameDataset:
        """The split's :class:`FrameDataset` (scenes read once, kept in memory)."""
        from pedpnp.data.sim import load_scene

        if split not in self.datasets:
            frames: list[RawFrame] = []
            for seed in self.seeds(split):
                frames.extend(load_scene(self.root / split / f"scene_{seed:06d}.npz"))
            self.datasets[split] = FrameDataset(
                frames, self.voxelizer, self.scene_grid, self.occupancy_radius
            )
        return self.datasets[split]

    def setup(self, stage: str | None = None) -> None:
        for split in self.splits:
            self.load(split)

    def _loader(self, split: str, shuffle: bool) -> DataLoader:
        return DataLoader(
            self.load(split),
            batch_size=self.batch_size,
            shuffle=shuffle,
            num_workers=self.num_workers,
            collate_fn=collate,
            persistent_workers=self.num_workers > 0,
        )

    def train_dataloader(self) -> DataLoader:
        return self._loader("train", shuffle=True)

    def val_dataloader(self) -> DataLoader:
        return self._loader("val", shuffle=False)

    def test_dataloader(self) -> DataLoader:
        return self._loader("test", shuffle=False)
