"""The ETH/UCY LightningDataModule: real tracks replayed through the sensor model, cached."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from pedpnp.core.io import file_sha256
from pedpnp.core.paths import ucy_dir
from pedpnp.data.cache import DataFileError
from pedpnp.data.datamodule import CachedDataModule, check_split_names, resolve_data_root
from pedpnp.data.simtown.config import SimConfig
from pedpnp.data.simtown.world import MAP_CHANNELS
from pedpnp.data.spec import FrameSpec

from .tracks import (
    check_history,
    check_timing,
    load_tracks,
    scene_t0s,
    tracks_config_hash,
    write_track_split,
)


class UCYDataModule(CachedDataModule):
    """Real ETH/UCY tracks replayed through the sensor model (:mod:`pedpnp.data.ucy.tracks`).

    ``files = {split: [file names under root]}`` picks the recordings of each split. ``splits``
    (``{split: [first, count]}``, the same key the ``scale`` presets set for SimTown) limits a split
    to ``count`` scenes (``first`` is ignored: recorded data has no seeds; count < 0 = all).
    ``spec`` is the :class:`~pedpnp.data.spec.FrameSpec` (``dt`` must be the annotation step,
    0.4 s); ``sim`` holds :class:`~pedpnp.data.simtown.SimKnobs` fields, of which the sensor, ego
    and timing ones are used (``num_parked_cars`` = static occluders per scene);
    ``history_steps`` (>= 1) annotated steps are observed up to each t0. ``root`` None: the
    packaged tracks (:func:`pedpnp.core.paths.ucy_dir`).

    The constructor parses every file: a bad row raises
    :class:`~pedpnp.data.cache.DataFileError` (``file:line``); a file whose annotation step is
    not ``data.spec.dt`` seconds, an empty ``files`` list or a train ``splits`` count of 0 raises
    ValueError; a train, val or test split whose files yield no frame raises DataFileError.
    """

    map_channel_names = MAP_CHANNELS

    def __init__(
        self,
        spec: FrameSpec | dict[str, Any],
        voxel: dict[str, float],
        files: dict[str, Sequence[str]],
        sim: dict[str, Any] | None = None,
        root: str | None = None,
        splits: dict[str, Sequence[int]] | None = None,
        history_steps: int = 8,
        cache_dir: str = ".cache",
        scene_stride: int = 4,
        occupancy_radius: float = 0.3,
        batch_size: int = 2,
        num_workers: int = 0,
        generate_workers: int = 1,
    ) -> None:
        self.sim_cfg = SimConfig.from_parts(spec, sim)
        super().__init__(
            self.sim_cfg.spec,
            voxel,
            scene_stride,
            occupancy_radius,
            batch_size,
            num_workers,
            generate_workers,
        )
        check_split_names(list(files), "files")
        self.data_root = resolve_data_root(root, default=ucy_dir())
        self.files = {k: [str(f) for f in v] for k, v in files.items()}
        for split, names in self.files.items():
            if not names:
                raise ValueError(
                    f"data.files.{split} is empty: the {split} split needs at least one file"
                )
        self.history_steps = check_history(history_steps)
        limits = dict(splits or {})
        check_split_names(list(limits), "splits")
        self.limits = {k: int(limits[k][1]) if k in limits else -1 for k in self.files}
        for split, lim in self.limits.items():
            if lim < -1 or (lim == 0 and split == "train"):
                raise ValueError(
                    f"data.splits.{split}={list(limits[split])}: count {lim} leaves the {split} "
                    "split empty; allowed: -1 (all scenes) or a count >= 1 (0 only for a val or "
                    "test split that pedpnp.simulate skips)"
                )
        self.splits = {k: self.files[k] for k in self.files}
        digests = {}
        for names in self.files.values():
            for name in names:
                path = self.data_root / name
                if not path.is_file():
                    raise ValueError(
                        f"data.files: {path} not found (set data.root or PEDPNP_UCY_ROOT to the "
                        "folder holding the ETH/UCY files; unset: the packaged ones)"
                    )
                digests[name] = file_sha256(path)
        self._check_scenes()
        key = tracks_config_hash(self.sim_cfg, self.files, digests)
        self.root = Path(cache_dir) / "ucy" / f"{key}-h{self.history_steps}"

    def split_key(self, split: str) -> str:
        """UCY splits are chosen by ``data.files.<split>``."""
        return f"data.files.{split}"

    def _check_scenes(self) -> None:
        """Parse every file: its timing must match ``data.spec.dt`` and every split must yield
        at least one frame (DataFileError naming the split's files otherwise)."""
        for split, names in self.files.items():
            total, longest = 0, 0
            for name in names:
                path = self.data_root / name
                tracks = load_tracks(path)
                check_timing(tracks, self.sim_cfg.dt, str(path))
                steps = tracks.pos.shape[0]
                longest = max(longest, steps)
                total += len(scene_t0s(steps, self.sim_cfg, self.sim_cfg.dt, self.history_steps))
            if total == 0:
                cfg = self.sim_cfg
                per = round(cfg.frame_stride / cfg.dt)
                need = self.history_steps + cfg.spec.num_future + (cfg.frames_per_scene - 1) * per
                raise DataFileError(
                    f"{self.data_root}: data.files.{split}={names} yield no frame: a scene needs "
                    f"a file of at least {need} annotated steps (data.history_steps + horizon/dt "
                    f"+ (frames_per_scene - 1) * frame_stride/dt; the longest has {longest})"
                )

    def prepare_data(self) -> None:
        """Replay missing scenes of every split (resumes an interrupted run)."""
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
                workers=self.generate_workers,
            )

    def scene_files(self, split: str) -> list[Path]:
        return sorted((self.root / split).glob("scene_*.npz"))
