"""Datasets of model-ready :class:`Frame` s and the base LightningDataModule of every dataset.

Caches live in ``cache_dir/<dataset>/<config hash>/<split>/scene_XXXXXX.npz``: generated on first
use (with a progress bar), reused afterwards, and keyed by the config (and, for tracks, the files'
contents) so a changed config never reads stale frames.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, DistributedSampler, Sampler

from pedpnp.core.geometry import BEVGrid, rasterize_discs
from pedpnp.core.paths import REPO_ROOT as _REPO
from pedpnp.data.cache import DataFileError, load_scene
from pedpnp.data.spec import FrameSpec, frame_spec
from pedpnp.data.types import Frame, RawFrame, collate
from pedpnp.data.voxelize import Voxelizer


class FrameDataset(Dataset):
    """Voxelizes raw frames and rasterises their scene-occupancy targets on access.

    ``occupancy`` is ``(T, H_s, W_s)`` over ``scene_grid``: a cell is 1 at step t when its centre lies
    within ``occupancy_radius`` of a labelled pedestrian's centroid, or holds the centroid (see
    :func:`~pedpnp.core.geometry.rasterize_discs`). Every labelled pedestrian counts, seen or not.
    ``scenes`` gives each frame's scene (an index into ``scene_names``); default: one scene.
    """

    def __init__(
        self,
        frames: Sequence[RawFrame],
        voxelizer: Voxelizer,
        scene_grid: BEVGrid,
        occupancy_radius: float = 0.3,
        scenes: Sequence[int] | None = None,
        scene_names: Sequence[str] | None = None,
    ) -> None:
        self.frames = list(frames)
        self.voxelizer, self.scene_grid = voxelizer, scene_grid
        self.occupancy_radius = occupancy_radius
        self.scenes = [0] * len(self.frames) if scenes is None else [int(s) for s in scenes]
        if len(self.scenes) != len(self.frames):
            raise ValueError(f"{len(self.scenes)} scene indices for {len(self.frames)} frames")
        names = [f"scene{i}" for i in range(max(self.scenes, default=-1) + 1)]
        self.scene_names = list(scene_names) if scene_names is not None else names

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
            gt_velocity=None
            if raw.gt_velocity is None
            else torch.from_numpy(raw.gt_velocity.astype(np.float32)),
        )


class EpochSampler(DistributedSampler):
    """Training order as a function of ``(seed, epoch)`` only, resumable mid-epoch.

    The default ``shuffle=True`` draws its permutation from the global RNG, whose state after a
    restore differs from an uninterrupted run's; this sampler draws from a generator seeded with
    ``(seed, epoch)`` instead. :meth:`resume_from` leaves out the samples a resumed epoch already
    trained on; a whole epoch or more starts the next epoch. Under ``torch.distributed`` each rank
    takes every ``world_size``-th index of the permutation (padded by wrapping, as
    ``DistributedSampler`` does). It subclasses
    ``DistributedSampler`` only so that Lightning keeps it instead of wrapping it in a second
    sharding sampler; none of the parent's state is used.
    """

    def __init__(self, num_samples: int, seed: int = 0, shuffle: bool = True) -> None:
        Sampler.__init__(self)  # not DistributedSampler's: it needs a process group
        self.num_samples, self.seed, self.shuffle = int(num_samples), int(seed), shuffle
        self.epoch = 0
        self._resume_at: tuple[int, int] | None = None

    def set_epoch(self, epoch: int) -> None:
        """Called by Lightning before each epoch."""
        self.epoch = int(epoch)

    def resume_from(self, epoch: int, skip: int) -> None:
        """Leave out the first ``skip`` samples of ``epoch`` (where a checkpoint was in its data)
        at the next iteration. When Lightning then sets a later epoch (a checkpoint saved after
        its epoch's last batch, as the one after validation is), that epoch starts whole."""
        self.epoch, self._resume_at = int(epoch), (int(epoch), int(skip))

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
        epoch, skip = self.epoch, 0
        if self._resume_at is not None:
            at, count = self._resume_at
            self._resume_at = None
            skip = count if epoch == at else 0
        if skip >= len(self) > 0:  # resumed after the epoch's last batch: the next epoch
            epoch, skip = epoch + 1, 0
            self.epoch = epoch
        yield from self.order(epoch)[skip:]


class SceneBatchSampler(Sampler[list[int]]):
    """Evaluation batches that never mix scenes: consecutive frames of one scene, at most
    ``batch_size`` per batch, in dataset order. ``batch_scenes[i]`` is batch ``i``'s scene, which
    the scene bootstrap (:mod:`pedpnp.metrics.bootstrap`) records its metric states under. The
    metrics do not depend on how frames are batched; only the scene-aligned cut does."""

    def __init__(self, scenes: Sequence[int], batch_size: int) -> None:
        if batch_size < 1:
            raise ValueError(f"data.batch_size must be >= 1, got {batch_size}")
        self.batches: list[list[int]] = []
        self.batch_scenes: list[int] = []
        for i, scene in enumerate(scenes):
            if (
                not self.batches
                or self.batch_scenes[-1] != scene
                or (len(self.batches[-1]) == batch_size)
            ):
                self.batches.append([])
                self.batch_scenes.append(int(scene))
            self.batches[-1].append(i)

    def __iter__(self) -> Iterator[list[int]]:
        return iter([list(b) for b in self.batches])

    def __len__(self) -> int:
        return len(self.batches)


class CachedDataModule(L.LightningDataModule):
    """Shared machinery: grids, voxelizer, in-memory splits and loaders over cached scene files.

    ``spec`` is the :class:`~pedpnp.data.spec.FrameSpec` (or a mapping of its fields: ``data.spec``)
    that sets the input grid, sweeps and horizon; ``voxel`` holds ``z_min``, ``z_max``, ``z_res``;
    ``scene_stride`` is the backbone's down-sampling (the scene grid is the input grid at ``stride``
    times its cell size). Subclasses set ``self.root`` (the cache folder) and
    :attr:`map_channel_names`, and implement :meth:`prepare_data` and :meth:`scene_files`.
    """

    #: The dataset's map raster channels, in order.
    map_channel_names: tuple[str, ...] = ()

    def __init__(
        self,
        spec: FrameSpec | dict[str, Any],
        voxel: dict[str, float],
        scene_stride: int,
        occupancy_radius: float,
        batch_size: int,
        num_workers: int,
        generate_workers: int,
    ) -> None:
        super().__init__()
        self.spec = frame_spec(spec)
        self.input_grid = self.spec.grid
        self.scene_grid = self.input_grid.scaled(scene_stride)
        self.voxelizer = Voxelizer(self.input_grid, num_sweeps=self.spec.num_sweeps, **voxel)
        self.occupancy_radius = occupancy_radius
        self.batch_size, self.num_workers = batch_size, num_workers
        self.generate_workers = generate_workers
        self.datasets: dict[str, FrameDataset] = {}
        self.splits: dict[str, Any] = {}
        #: the batches of the last single-process val / test loader made (scene bootstrap)
        self.eval_batches: dict[str, SceneBatchSampler] = {}
        self.root = Path(".")
        #: seed of the training order (:class:`EpochSampler`); ``pedpnp.train`` sets ``cfg.seed``
        self.seed = 0
        self._resume: tuple[int, int] | None = None

    @property
    def num_steps(self) -> int:
        """``T``: future steps per label."""
        return self.spec.num_future

    @property
    def map_channels(self) -> int:
        """How many map raster channels the frames carry."""
        if not self.map_channel_names:
            raise NotImplementedError(f"{type(self).__name__} sets no map_channel_names")
        return len(self.map_channel_names)

    def scene_files(self, split: str) -> list[Path]:
        """The cache files of ``split``, in order."""
        raise NotImplementedError

    def split_key(self, split: str) -> str:
        """The config key that selects ``split``'s data (named by the empty-split error)."""
        return f"data.splits.{split}"

    def load(self, split: str) -> FrameDataset:
        """The split's :class:`FrameDataset` (scenes read once, kept in memory); a split with no
        frames raises :class:`~pedpnp.data.cache.DataFileError` naming :meth:`split_key`."""
        if split not in self.datasets:
            frames: list[RawFrame] = []
            scenes: list[int] = []
            paths = self.scene_files(split)
            for i, path in enumerate(paths):
                loaded = load_scene(path)
                frames.extend(loaded)
                scenes.extend([i] * len(loaded))
            if not frames:
                raise DataFileError(
                    f"{self.root / split}: the {split} split has no frames (check "
                    f"{self.split_key(split)}: train, val and test must not be empty)"
                )
            self.datasets[split] = FrameDataset(
                frames,
                self.voxelizer,
                self.scene_grid,
                self.occupancy_radius,
                scenes=scenes,
                scene_names=[p.stem for p in paths],
            )
        return self.datasets[split]

    def reference_fit_data(self, split: str = "train") -> dict[str, torch.Tensor] | None:
        """What the constant-velocity reference's sigma is fitted on (``fit_cv_sigma`` of
        :mod:`pedpnp.metrics.reference`): the labelled pedestrians of ``split`` concatenated,
        ``velocity (N, 2)`` (NaN: no past), ``start (N, 2)``, ``future (N, T, 2)``, ``valid (N,
        T)``. None when the split is not configured or none of its frames carries a velocity."""
        if split not in self.splits:
            return None
        frames = [f for f in self.load(split).frames if f.gt_velocity is not None]
        if not frames:
            return None

        def cat(arrays: list[np.ndarray], dtype: type) -> torch.Tensor:
            return torch.from_numpy(np.concatenate(arrays, 0).astype(dtype))

        return {
            "velocity": cat([f.gt_velocity for f in frames], np.float32),  # type: ignore[misc]
            "start": cat([f.gt_boxes[:, :2] for f in frames], np.float32),
            "future": cat([f.gt_future for f in frames], np.float32),
            "valid": cat([f.gt_future_valid for f in frames], bool),
        }

    def setup(self, stage: str | None = None) -> None:
        for split in self.splits:
            self.load(split)

    def _loader(self, split: str, shuffle: bool) -> DataLoader:
        dataset, sampler = self.load(split), None
        distributed = torch.distributed.is_available() and torch.distributed.is_initialized()
        if not shuffle and not distributed:  # evaluation on one process: scene-aligned batches
            batches = SceneBatchSampler(dataset.scenes, self.batch_size)
            self.eval_batches[split] = batches
            return DataLoader(
                dataset,
                batch_sampler=batches,
                num_workers=self.num_workers,
                collate_fn=collate,
                persistent_workers=self.num_workers > 0,
            )
        if not shuffle and distributed:
            # Evaluation under DDP: every frame once over the ranks. Lightning's default
            # DistributedSampler pads with repeated frames, which the metrics would count twice.
            from lightning.pytorch.overrides.distributed import UnrepeatedDistributedSampler

            sampler = UnrepeatedDistributedSampler(dataset, shuffle=False)
        if shuffle:  # training: an order that depends on (seed, epoch) only, resumable
            sampler = EpochSampler(len(dataset), self.seed, shuffle=True)
            if self._resume is not None:
                epoch, batches = self._resume
                sampler.resume_from(epoch, batches * self.batch_size)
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
        """Restore the training order of a checkpoint (used by the next ``train_dataloader``).
        Lightning then warns that a mid-epoch resume "can cause unreliable results" unless the
        dataloader is resumable; :class:`EpochSampler` is, so the warning is silenced here, in
        every process that restores (DDP's spawned ranks too)."""
        if "epoch" in state_dict:
            self._resume = (int(state_dict["epoch"]), int(state_dict["batches"]))
        warnings.filterwarnings("ignore", message=".*resuming from a checkpoint that ended before")

    def val_dataloader(self) -> DataLoader:
        return self._loader("val", shuffle=False)

    def test_dataloader(self) -> DataLoader:
        return self._loader("test", shuffle=False)


def check_split_names(names: Sequence[str], key: str) -> None:
    """A ValueError naming ``data.<key>`` unless every name is train, val or test."""
    for name in names:
        if name not in ("train", "val", "test"):
            raise ValueError(f"data.{key}: unknown split {name!r}; allowed: train, val, test")


def resolve_data_root(root: str | Path | None, default: Path | None = None) -> Path:
    """``root`` as given when it exists (absolute, or relative to the working directory), else
    relative to the repository root (so ``data/x`` works from any directory); ``root`` None or
    empty: ``default`` (a packaged folder, :func:`pedpnp.core.paths.resource_path`)."""
    if root is None or str(root) == "":
        if default is None:
            raise ValueError("data.root is not set and this dataset has no packaged default")
        return default
    path = Path(root).expanduser()
    if path.is_absolute() or path.exists() or not (_REPO / path).exists():
        return path
    return _REPO / path
