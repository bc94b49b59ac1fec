"""The nuScenes LightningDataModule (``data=nuscenes``).

Cache. ``cache_dir/nuscenes/<key>/<split>/scene_NNNNNN.npz`` (NNNNNN: the number in the scene's
name) in SimTown's format, a manifest per split, atomic writes, resume: the JSON tables are read
once, by the first ``prepare_data`` that finds a scene missing, never during training. The key
hashes the grid, sweeps, horizon, options, version, root, scene lists and the tables' and maps'
sizes and modification times (not their bytes: trainval's tables are gigabytes).
"""

from __future__ import annotations

import logging
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from pedpnp.core.io import stable_hash
from pedpnp.data.cache import SceneJob, write_split
from pedpnp.data.datamodule import CachedDataModule, check_split_names, resolve_data_root
from pedpnp.data.spec import FrameSpec
from pedpnp.data.types import RawFrame

from .frames import scene_frames
from .maps import MAP_CHANNELS, MapExpansion
from .tables import (
    KEYFRAME_DT,
    PEDESTRIAN_CATEGORIES,
    TABLES,
    NuScenesDB,
    NuScenesError,
    read_table,
    scene_number,
    split_scene_names,
    version_folder,
)

log = logging.getLogger(__name__)

READER_VERSION = 2  # 2: counted num_lidar_pts, dangling prev, category patterns


class NuScenesDataModule(CachedDataModule):
    """nuScenes keyframes as :class:`~pedpnp.data.types.Frame` s (see the module docstring).

    ``root`` (required) holds ``<version>/``, ``samples/``, ``sweeps/`` and ``maps/``.
    ``scene_splits = {split: devkit split name | [scene names]}``; ``splits`` (``{split: [first,
    count]}``, the key the ``scale`` presets set) keeps the first ``count`` scenes of a split
    (``first`` is ignored; count < 0 = all). ``spec`` is the
    :class:`~pedpnp.data.spec.FrameSpec` (``data.spec``); its ``dt`` must be a multiple of the
    0.5 s keyframe step. ``sim`` (simulator knobs the ``scale`` presets set for SimTown) is
    accepted and unused. ``keyframe_stride`` keyframes
    between frames, ``sweep_stride`` LiDAR sweeps (20 Hz) between stacked sweeps,
    ``min_point_range`` metres around the sensor dropped. ``pedestrian_categories``: glob
    patterns over ``category.name`` that make an annotation a pedestrian (default
    ``["human.pedestrian.*"]``; a Lyft Level-5 database: ``["pedestrian"]``). ``generate_workers`` is accepted for the
    shared presets; preparation runs in this process (the tables are loaded once).
    """

    map_channel_names = MAP_CHANNELS

    def __init__(
        self,
        spec: FrameSpec | dict[str, Any],
        voxel: dict[str, float],
        root: str | None = None,
        version: str = "v1.0-mini",
        scene_splits: dict[str, Any] | None = None,
        splits: dict[str, Sequence[int]] | None = None,
        keyframe_stride: int = 1,
        sweep_stride: int = 1,
        min_point_range: float = 1.0,
        pedestrian_categories: Sequence[str] = PEDESTRIAN_CATEGORIES,
        cache_dir: str = ".cache",
        scene_stride: int = 4,
        occupancy_radius: float = 0.3,
        batch_size: int = 2,
        num_workers: int = 0,
        generate_workers: int = 1,
        sim: dict[str, Any] | None = None,
    ) -> None:
        if not root:
            raise ValueError(
                "data.root is not set: point it at your nuScenes copy (the folder holding "
                "v1.0-mini/ or v1.0-trainval/, samples/, sweeps/, maps/), e.g. "
                "data.root=/data/nuscenes, or set PEDPNP_NUSCENES_ROOT"
            )
        super().__init__(
            spec, voxel, scene_stride, occupancy_radius, batch_size, num_workers, generate_workers
        )
        c = self.spec
        for axis in ("height", "width"):
            if getattr(self.input_grid, axis) % 8:
                raise ValueError(
                    f"data.spec: the input grid's {axis} ({getattr(self.input_grid, axis)} cells) "
                    "must be a multiple of 8 (the backbone down-samples by 8)"
                )
        ratio = c.dt / KEYFRAME_DT
        if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
            raise ValueError(
                f"data.spec.dt = {c.dt}: must be a multiple of the 0.5 s keyframe step"
            )
        for name, v in (("keyframe_stride", keyframe_stride), ("sweep_stride", sweep_stride)):
            if int(v) != v or v < 1:
                raise ValueError(f"data.{name} = {v!r}: must be a positive integer")
        if min_point_range < 0:
            raise ValueError(f"data.min_point_range = {min_point_range!r}: must be >= 0")
        self.future_step = round(ratio)
        self.keyframe_stride, self.sweep_stride = int(keyframe_stride), int(sweep_stride)
        self.min_point_range = float(min_point_range)
        if isinstance(pedestrian_categories, str) or not all(
            isinstance(p, str) and p for p in pedestrian_categories
        ):
            raise ValueError(
                f"data.pedestrian_categories = {pedestrian_categories!r}: must be a list of "
                "category name patterns, e.g. ['human.pedestrian.*'] or ['pedestrian']"
            )
        self.pedestrian_categories = tuple(pedestrian_categories)
        self.data_root = resolve_data_root(root)
        self.version = str(version)
        folder = version_folder(self.data_root, self.version)
        for name in TABLES:
            if not (folder / f"{name}.json").is_file():
                raise NuScenesError(f"{folder / f'{name}.json'}: nuScenes table missing")
        wanted = dict(scene_splits or {"train": "train", "val": "val", "test": "val"})
        check_split_names(list(wanted), "scene_splits")
        limits = dict(splits or {})
        check_split_names(list(limits), "splits")
        rows = read_table(folder, "scene")
        present = {r["name"]: j for j, r in enumerate(rows)}
        numbers = {n: scene_number(n, j) for n, j in present.items()}
        if len(set(numbers.values())) < len(numbers):
            numbers = dict(present)  # names without unique numbers: the scene table's row
        self.numbers = numbers
        self.splits = {}
        for split, s in wanted.items():
            want = split_scene_names(s, self.version)
            names = [n for n in want if n in present]
            if not names:
                raise NuScenesError(
                    f"{folder / 'scene.json'}: none of the {len(want)} scenes of split "
                    f"{split} = {s!r} is in {self.version}"
                )
            count = int(limits[split][1]) if split in limits else -1
            self.splits[split] = names if count < 0 else names[:count]
        key = self._cache_key(folder)
        self.root = Path(cache_dir) / "nuscenes" / key
        self._db: NuScenesDB | None = None
        self._maps: dict[str, MapExpansion | None] = {}

    def _cache_key(self, folder: Path) -> str:
        def stat(p: Path) -> list[Any]:
            st = p.stat()
            return [p.name, st.st_size, st.st_mtime_ns]

        maps = sorted((self.data_root / "maps" / "expansion").glob("*.json"))
        c = self.spec
        blob = {
            "reader": READER_VERSION,
            "grid": [c.x_min, c.x_max, c.y_min, c.y_max, c.resolution],
            "num_sweeps": c.num_sweeps,
            "horizon": c.horizon,
            "dt": c.dt,
            "options": [self.keyframe_stride, self.sweep_stride, self.min_point_range],
            "pedestrian_categories": list(self.pedestrian_categories),
            "root": str(self.data_root.resolve()),
            "version": self.version,
            "splits": self.splits,
            "tables": [stat(folder / f"{n}.json") for n in sorted(TABLES)],
            "maps": [stat(p) for p in maps],
        }
        return stable_hash(blob)

    def scene_file(self, split: str, name: str) -> Path:
        return self.root / split / f"scene_{self.numbers[name]:06d}.npz"

    def scene_files(self, split: str) -> list[Path]:
        return [self.scene_file(split, n) for n in self.splits[split]]

    def database(self) -> NuScenesDB:
        """The tables, read on first use."""
        if self._db is None:
            log.info("reading nuScenes %s tables from %s", self.version, self.data_root)
            self._db = NuScenesDB(self.data_root, self.version, self.pedestrian_categories)
        return self._db

    def map_expansion(self, location: str) -> MapExpansion | None:
        """The location's map, or None with a warning naming the missing file."""
        if location not in self._maps:
            path = self.data_root / "maps" / "expansion" / f"{location}.json"
            if path.is_file():
                self._maps[location] = MapExpansion(path)
            else:
                warnings.warn(
                    f"{path}: nuScenes map expansion not found; the {len(MAP_CHANNELS)} map "
                    f"channels of {location} frames are empty (unpack the map expansion into "
                    f"{path.parent})",
                    stacklevel=2,
                )
                self._maps[location] = None
        return self._maps[location]

    def build_scene(self, name: str) -> list[RawFrame]:
        """The frames of scene ``name`` read from the database (no cache)."""
        db = self.database()
        return scene_frames(
            db,
            name,
            self.input_grid,
            num_sweeps=self.spec.num_sweeps,
            num_future=self.num_steps,
            future_step=self.future_step,
            keyframe_stride=self.keyframe_stride,
            sweep_stride=self.sweep_stride,
            min_point_range=self.min_point_range,
            map_expansion=self.map_expansion(db.location(db.scenes[name])),
            scene_id=self.numbers[name],
        )

    def prepare_data(self, progress: bool = True) -> None:
        """Write the missing scene files of every split and its manifest (resumes; a scene
        already cached for another split, e.g. test = val, is copied). The tables are read only
        when a scene has to be built."""
        g = self.input_grid
        for split, names in self.splits.items():
            jobs = [
                SceneJob(
                    self.scene_file(split, n).name,
                    self.build_scene,
                    (n,),
                    copy_from=tuple(self.scene_file(o, n) for o in self.splits if o != split),
                )
                for n in names
            ]
            header = {
                "dataset": "nuscenes",
                "reader_version": READER_VERSION,
                "root": str(self.data_root),
                "version": self.version,
                "split": split,
                "scenes": names,
                "map_channels": list(MAP_CHANNELS),
                "grid": [g.x_min, g.x_max, g.y_min, g.y_max, g.resolution],
                "num_sweeps": self.spec.num_sweeps,
                "horizon": self.spec.horizon,
                "dt": self.spec.dt,
            }
            write_split(
                self.root / split, jobs, header, progress=progress, desc=f"nuscenes {split}"
            )
