"""Datasets of model-ready :class:`Frame` s and the LightningDataModules over SimTown and UCY.

Caches live in ``cache_dir/<dataset>/<config hash>/<split>/scene_XXXXXX.npz``: generated on first
use (with a progress bar), reused afterwards, and keyed by the config (and, for tracks, the files'
contents) so a changed config never reads stale frames.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, DistributedSampler, Sampler

from pedpnp.core.geometry import BEVGrid, rasterize_discs
from pedpnp.core.paths import REPO_ROOT as _REPO
from pedpnp.data.types import Frame, RawFrame, collate
from pedpnp.data.voxelize import Voxelizer


class FrameDataset(Dataset):
    """Voxelizes raw frames and rasterises their scene-occupancy targets on access.

    ``occupancy`` is ``(T, H_s, W_s)`` over ``scene_grid``: a cell is 1 at step t when its centre lies
    within ``occupancy_radius`` of a labelled pedestrian's centroid, or holds the centroid (see
    :func:`~pedpnp.core.geometry.rasterize_discs`). Every labelled pedestrian counts, seen or not.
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


class EpochSampler(DistributedSampler):
    """Training order as a function of ``(seed, epoch)`` only, resumable mid-epoch.

    The default ``shuffle=True`` draws its permutation from the global RNG, whose state after a
    restore differs from an uninterrupted run's; this sampler draws from a generator seeded with
    ``(seed, epoch)`` instead. ``skip`` samples at the start of the next iteration are left out
    (the batches a resumed epoch already trained on); ``skip`` of a whole epoch or more starts
    the next epoch. Under ``torch.distributed`` each rank takes every ``world_size``-th index of
    the permutation (padded by wrapping, as ``DistributedSampler`` does). It subclasses
    ``DistributedSampler`` only so that Lightning keeps it instead of wrapping it in a second
    sharding sampler; none of the parent's state is used.
    """

    def __init__(self, num_samples: int, seed: int = 0, shuffle: bool = True) -> None:
        Sampler.__init__(self)  # not DistributedSampler's: it needs a process group
        self.num_samples, self.seed, self.shuffle = int(num_samples), int(seed), shuffle
        self.epoch, self.skip = 0, 0

    def set_epoch(self, epoch: int) -> None:
        """Called by Lightning before each epoch."""
        self.epoch = int(epoch)

    def _shard(self) -> tuple[int, int]:
        dist = torch.distributed
        if dist.is_available() and dist.is_initialized():
            return dist.get_rank(), dist.get_world_size()
        return 0, 1

    def __len__(self) -> int:
        _, world = self._shard()
        return -(-self.num_samples // world)

    def order(self, epoch: int) -> list[int]:
        """This rank's sample indices of ``epoch``."""
        if self.shuffle:
            seq = np.random.SeedSequence([self.seed & 0xFFFFFFFF, int(epoch)])
            g = torch.Generator().manual_seed(int(seq.generate_state(1)[0]))
            perm = torch.randperm(self.num_samples, generator=g).tolist()
        else:
            perm = list(range(self.num_samples))
        rank, world = self._shard()
        total = len(self) * world
        perm = (perm * (total // max(len(perm), 1) + 1))[:total] if perm else perm
        return perm[rank::world]

    def __iter__(self) -> Iterator[int]:
        epoch, skip = self.epoch, self.skip
        self.skip = 0
        if skip >= len(self) > 0:  # resumed after the epoch's last batch: the next epoch
            epoch, skip = epoch + 1, 0
            self.epoch = epoch
        yield from self.order(epoch)[skip:]


class _CachedDataModule(L.LightningDataModule):
    """Shared machinery: grids, voxelizer, in-memory splits and loaders over cached scene files.

    Subclasses set ``self.root`` (the cache folder) and implement :meth:`prepare_data` and
    :meth:`scene_files`.
    """

    def __init__(
        self,
        sim: dict[str, Any],
        voxel: dict[str, float],
        scene_stride: int,
        occupancy_radius: float,
        batch_size: int,
        num_workers: int,
        generate_workers: int,
    ) -> None:
        super().__init__()
        from pedpnp.data.simtown import SimConfig

        self.sim_cfg = SimConfig(**dict(sim))
        c = self.sim_cfg
        self.input_grid = BEVGrid(c.x_min, c.x_max, c.y_min, c.y_max, c.resolution)
        self.scene_grid = self.input_grid.scaled(scene_stride)
        self.voxelizer = Voxelizer(self.input_grid, num_sweeps=c.num_sweeps, **voxel)
        self.occupancy_radius = occupancy_radius
        self.batch_size, self.num_workers = batch_size, num_workers
        self.generate_workers = generate_workers
        self.datasets: dict[str, FrameDataset] = {}
        self.splits: dict[str, Any] = {}
        self.root = Path(".")
        #: seed of the training order (:class:`EpochSampler`); ``pedpnp.train`` sets ``cfg.seed``
        self.seed = 0
        self.resumable_order = True
        self._resume: tuple[int, int] | None = None

    @property
    def num_steps(self) -> int:
        return round(self.sim_cfg.horizon / self.sim_cfg.dt)

    @property
    def map_channels(self) -> int:
        from pedpnp.data.simtown import MAP_CHANNELS

        return len(MAP_CHANNELS)

    def scene_files(self, split: str) -> list[Path]:
        raise NotImplementedError

    def load(self, split: str) -> FrameDataset:
        """The split's :class:`FrameDataset` (scenes read once, kept in memory)."""
        from pedpnp.data.simtown import load_scene

        if split not in self.datasets:
            frames: list[RawFrame] = []
            for path in self.scene_files(split):
                frames.extend(load_scene(path))
            self.datasets[split] = FrameDataset(
                frames, self.voxelizer, self.scene_grid, self.occupancy_radius
            )
        return self.datasets[split]

    def setup(self, stage: str | None = None) -> None:
        for split in self.splits:
            self.load(split)

    def _loader(self, split: str, shuffle: bool) -> DataLoader:
        dataset, sampler = self.load(split), None
        if not shuffle and torch.distributed.is_available() and torch.distributed.is_initialized():
            # Evaluation under DDP: every frame once over the ranks. Lightning's default
            # DistributedSampler pads with repeated frames, which the metrics would count twice.
            from lightning.pytorch.overrides.distributed import UnrepeatedDistributedSampler

            sampler = UnrepeatedDistributedSampler(dataset, shuffle=False)
        if shuffle:  # training: an order that depends on (seed, epoch) only, resumable
            sampler = EpochSampler(len(dataset), self.seed, shuffle=True)
            if self._resume is not None:
                sampler.epoch, batches = self._resume
                sampler.skip = batches * self.batch_size
                self._resume = None
        return DataLoader(
            dataset,
            batch_size=self.batch_size,
            sampler=sampler,
            num_workers=self.num_workers,
            collate_fn=collate,
            persistent_workers=self.num_workers > 0,
        )

    def train_dataloader(self) -> DataLoader:
        return self._loader("train", shuffle=True)

    def state_dict(self) -> dict[str, Any]:
        """Where training is in the data: ``epoch`` and the ``batches`` of it already trained on
        (saved in every checkpoint, so a resumed run continues the same order)."""
        trainer = self.trainer
        if trainer is None:
            return {}
        progress = trainer.fit_loop.epoch_loop.batch_progress.current
        return {"epoch": int(trainer.current_epoch), "batches": int(progress.processed)}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Restore the training order of a checkpoint (used by the next ``train_dataloader``)."""
        if "epoch" in state_dict:
            self._resume = (int(state_dict["epoch"]), int(state_dict["batches"]))

    def val_dataloader(self) -> DataLoader:
        return self._loader("val", shuffle=False)

    def test_dataloader(self) -> DataLoader:
        return self._loader("test", shuffle=False)


def _check_split_names(names: Sequence[str], key: str) -> None:
    for name in names:
        if name not in ("train", "val", "test"):
            raise ValueError(f"data.{key}: unknown split {name!r}; allowed: train, val, test")


class SimTownDataModule(_CachedDataModule):
    """SimTown splits by scene seed: ``splits = {split: [first_seed, num_scenes]}``.

    ``sim`` holds :class:`~pedpnp.data.simtown.SimConfig` fields; ``voxel`` holds ``z_min``, ``z_max``,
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
        super().__init__(
            sim, voxel, scene_stride, occupancy_radius, batch_size, num_workers, generate_workers
        )
        from pedpnp.data.simtown import sim_config_hash

        _check_split_names(list(splits), "splits")
        self.splits = {k: (int(v[0]), int(v[1])) for k, v in splits.items()}
        self.root = Path(cache_dir) / "simtown" / sim_config_hash(self.sim_cfg)

    def seeds(self, split: str) -> list[int]:
        first, count = self.splits[split]
        return list(range(first, first + count))

    def scene_files(self, split: str) -> list[Path]:
        return [self.root / split / f"scene_{seed:06d}.npz" for seed in self.seeds(split)]

    def prepare_data(self) -> None:
        """Generate missing scenes of every split (resumes an interrupted generation)."""
        from pedpnp.data.simtown import write_split

        for split in self.splits:
            write_split(
                self.sim_cfg, self.root, split, self.seeds(split), workers=self.generate_workers
            )


#: The repository root of a source checkout (``src/pedpnp/data/`` -> three levels up).


def resolve_data_root(root: str | Path) -> Path:
    """``root`` as given when it exists (absolute, or relative to the working directory), else
    relative to the repository root (so ``../shared/data/eth_ucy`` works from any directory)."""
    path = Path(root).expanduser()
    if path.is_absolute() or path.exists() or not (_REPO / path).exists():
        return path
    return _REPO / path


class UCYDataModule(_CachedDataModule):
    """Real ETH/UCY tracks replayed through the sensor model (:mod:`pedpnp.data.ucy.tracks`).

    ``files = {split: [file names under root]}`` picks the recordings of each split. ``splits``
    (``{split: [first, count]}``, the same key the ``scale`` presets set for SimTown) limits a split
    to ``count`` scenes (``first`` is ignored: recorded data has no seeds; count < 0 = all).
    ``sim`` holds :class:`~pedpnp.data.simtown.SimConfig` fields, of which the grid, sensor, ego and
    timing ones are used (``dt`` must be the annotation step, 0.4 s; ``num_parked_cars`` = static
    occluders per scene); ``history_steps`` annotated steps must precede each t0.
    """

    def __init__(
        self,
        sim: dict[str, Any],
        voxel: dict[str, float],
        files: dict[str, Sequence[str]],
        root: str = "../shared/data/eth_ucy",
        splits: dict[str, Sequence[int]] | None = None,
        history_steps: int = 8,
        cache_dir: str = ".cache",
        scene_stride: int = 4,
        occupancy_radius: float = 0.3,
        batch_size: int = 2,
        num_workers: int = 0,
        generate_workers: int = 1,
    ) -> None:
        super().__init__(
            sim, voxel, scene_stride, occupancy_radius, batch_size, num_workers, generate_workers
        )
        from pedpnp.data.simtown.generate import _sha256
        from pedpnp.data.ucy.tracks import tracks_config_hash

        _check_split_names(list(files), "files")
        self.data_root = resolve_data_root(root)
        self.files = {k: [str(f) for f in v] for k, v in files.items()}
        self.history_steps = int(history_steps)
        limits = dict(splits or {})
        _check_split_names(list(limits), "splits")
        self.limits = {k: int(limits[k][1]) if k in limits else -1 for k in self.files}
        self.splits = {k: self.files[k] for k in self.files}
        digests = {}
        for names in self.files.values():
            for name in names:
                path = self.data_root / name
                if not path.is_file():
                    raise ValueError(
                        f"data.files: {path} not found (set data.root or PEDPNP_UCY_ROOT to the "
                        "folder holding the ETH/UCY files)"
                    )
                digests[name] = _sha256(path)
        key = tracks_config_hash(self.sim_cfg, self.files, digests)
        self.root = Path(cache_dir) / "ucy" / f"{key}-h{self.history_steps}"

    def prepare_data(self) -> None:
        """Replay missing scenes of every split (resumes an interrupted run)."""
        from pedpnp.data.ucy.tracks import write_track_split

        for split, names in self.files.items():
            lim = self.limits[split]
            write_track_split(
                self.sim_cfg,
                self.root,
                split,
                [self.data_root / n for n in names],
                history=self.history_steps,
                dt=self.sim_cfg.dt,
                max_scenes=None if lim < 0 else lim,
            )

    def scene_files(self, split: str) -> list[Path]:
        return sorted((self.root / split).glob("scene_*.npz"))
