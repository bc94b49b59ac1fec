"""SimTown scenes: world + crowd + ego + LiDAR into :class:`~pedpnp.data.types.RawFrame` lists, and
their on-disk cache (one deterministic ``.npz`` per scene, plus a manifest per split).

Timeline of a scene (simulation step ``SIM_DT`` = 0.1 s; time 0 = the first sweep of the first
frame): frame ``f`` has ``t0 = (num_sweeps - 1) * sweep_dt + f * frame_stride``, its sweeps at
``t0 - k * sweep_dt`` (``k = 0 .. num_sweeps - 1``), its labels at ``t0 + j * dt`` (``j = 1 .. T``).
The ego drives along the right-hand lane towards a cruise speed drawn per scene from ``ego_speed``
(0 = parked, with probability ``ego_stop_prob``) and brakes for pedestrians in its lane. Each sweep
time is rendered once per scene and shared by the frames that use it. Pedestrians, crosswalks and
parked cars are placed along the stretch of street that the input region passes over during the
scene (plus 10 m), buildings along the LiDAR's reach.

Labels: every pedestrian alive at t0 whose centroid lies inside the input grid, seen or not;
``length = width = 2 * radius``; heading = walking direction (kept while standing). Future steps
after a pedestrian despawned are invalid and repeat its last position.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import os
import zipfile
import zlib
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from pedpnp.core.geometry import BEVGrid, wrap_angle
from pedpnp.data.lidar import LIDAR_PRESETS, LidarSpec, render_sweep
from pedpnp.data.types import RawFrame

from .agents import SIM_DT, CrowdParams, PedTracks, simulate_agents
from .world import (
    MAP_CHANNELS,
    World,
    boxes_to_ego,
    make_world,
    rasterize_map,
    segment_hits_boxes,
    world_to_ego,
)

#: Bump when the generator's output changes for the same config (invalidates caches).
#: v2: intersection with signals, moving cars, groups, jaywalkers, behaviour labels, 13 map channels.
GENERATOR_VERSION = 2
FILE_FORMAT = 2
#: Occlusion bits added to the behaviour labels: the 2D segment from the sensor to the pedestrian's
#: centroid at t0 crosses the footprint of a parked car / a moving car / a building. "In the open":
#: none of the three (other pedestrians may still occlude).
#: Seconds of crowd and traffic simulation before the first recorded step (see ``simulate_agents``).
WARMUP = 8.0
B_BEHIND_PARKED, B_BEHIND_MOVING, B_BEHIND_BUILDING = 32, 64, 128
#: Occluder kinds in ``extras["occluders"][:, 6]``.
OCC_PARKED, OCC_MOVING = 1, 2
#: Point coordinates are snapped to this grid (m), far below the range noise, so that the cache can
#: store them exactly as int16 (``|coordinate| < 163 m``; beyond that, as float32).
POINT_QUANTUM = 0.005
_ARRAYS = (
    "points",
    "points_sweep",
    "points_offsets",
    "map",
    "gt_boxes",
    "gt_future",
    "gt_future_valid",
    "gt_num_points",
    "actor_offsets",
    "behaviour",
    "track_id",
    "occluders",
    "occluder_offsets",
)


def _steps(name: str, value: float, allow_zero: bool = False) -> int:
    """``value`` seconds as a whole number of simulation steps, or a ValueError naming the field."""
    n = value / SIM_DT
    if abs(n - round(n)) > 1e-6 or round(n) < (0 if allow_zero else 1):
        raise ValueError(
            f"SimConfig: {name}={value!r} must be a {'non-negative' if allow_zero else 'positive'} "
            f"multiple of the simulation step {SIM_DT} s"
        )
    return round(n)


@dataclass
class SimConfig:
    """Everything that defines a SimTown dataset; ``SimConfig(**hydra_dict)`` works."""

    x_min: float = -20.0
    x_max: float = 20.0
    y_min: float = -20.0
    y_max: float = 20.0
    resolution: float = 0.25
    num_sweeps: int = 5
    sweep_dt: float = 0.1
    horizon: float = 3.0
    dt: float = 0.5
    frames_per_scene: int = 8
    frame_stride: float = 1.0
    num_pedestrians: int = 40
    crossing_prob: float = 0.5
    standing_prob: float = 0.1
    jaywalk_prob: float = 0.15
    group_prob: float = 0.3
    spawn_rate: float = 1.2
    num_parked_cars: int = 10
    num_moving_cars: int = 6
    ego_speed: tuple[float, float] = (0.0, 8.0)
    ego_stop_prob: float = 0.2
    #: ``custom`` (``beams`` evenly over ``fov_down..fov_up``) or a preset of
    #: :data:`~pedpnp.data.lidar.LIDAR_PRESETS` (``hdl32``, ``hdl64``, ``vlp16``), which sets
    #: ``beams``, ``fov_up`` and ``fov_down``.
    lidar_model: str = "custom"
    beams: int = 32
    fov_up: float = 3.0
    fov_down: float = -25.0
    azimuth_steps: int = 720
    max_range: float = 60.0
    range_noise: float = 0.02
    dropout: float = 0.05
    sensor_height: float = 1.8

    def __post_init__(self) -> None:
        if self.lidar_model != "custom":
            if self.lidar_model not in LIDAR_PRESETS:
                raise ValueError(
                    f"SimConfig: lidar_model={self.lidar_model!r}; allowed: custom, "
                    + ", ".join(sorted(LIDAR_PRESETS))
                )
            p = LIDAR_PRESETS[self.lidar_model]
            self.beams, self.fov_up, self.fov_down = p["beams"], p["fov_up"], p["fov_down"]
        try:
            self.ego_speed = tuple(float(v) for v in self.ego_speed)  # type: ignore[assignment]
        except TypeError as e:
            raise ValueError(f"SimConfig: ego_speed={self.ego_speed!r} must be [min, max]") from e
        for name in ("x_min", "x_max", "y_min", "y_max", "resolution", "sweep_dt", "horizon", "dt"):
            setattr(self, name, float(getattr(self, name)))
        if self.resolution <= 0:
            raise ValueError(f"SimConfig: resolution={self.resolution!r} must be > 0")
        try:
            self.grid  # noqa: B018
        except ValueError as e:
            raise ValueError(f"SimConfig: input grid is invalid: {e}") from e
        for name in ("num_sweeps", "frames_per_scene", "beams", "azimuth_steps"):
            v = getattr(self, name)
            if int(v) != v or v < 1:
                raise ValueError(f"SimConfig: {name}={v!r} must be a positive integer")
        if self.num_sweeps > 256:
            raise ValueError(f"SimConfig: num_sweeps={self.num_sweeps!r} must be <= 256")
        for name in ("num_pedestrians", "num_parked_cars", "num_moving_cars"):
            v = getattr(self, name)
            if int(v) != v or v < 0:
                raise ValueError(f"SimConfig: {name}={v!r} must be a non-negative integer")
        _steps("sweep_dt", self.sweep_dt)
        _steps("dt", self.dt)
        _steps("horizon", self.horizon)
        _steps("frame_stride", self.frame_stride)
        t = self.horizon / self.dt
        if abs(t - round(t)) > 1e-6:
            raise ValueError(
                f"SimConfig: horizon={self.horizon!r} must be a whole multiple of dt={self.dt!r}"
            )
        if self.spawn_rate < 0:
            raise ValueError(f"SimConfig: spawn_rate={self.spawn_rate!r} must be >= 0")
        for name in (
            "crossing_prob",
            "standing_prob",
            "jaywalk_prob",
            "group_prob",
            "ego_stop_prob",
        ):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"SimConfig: {name}={v!r} must lie in [0, 1]")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"SimConfig: dropout={self.dropout!r} must lie in [0, 1)")
        if len(self.ego_speed) != 2 or not 0.0 <= self.ego_speed[0] <= self.ego_speed[1]:
            raise ValueError(
                f"SimConfig: ego_speed={self.ego_speed!r} must be [min, max] with 0 <= min <= max"
            )
        if not -90.0 < self.fov_down < self.fov_up < 90.0:
            raise ValueError(
                f"SimConfig: fov_down={self.fov_down!r}, fov_up={self.fov_up!r} must satisfy "
                "-90 < fov_down < fov_up < 90 (degrees)"
            )
        for name in ("max_range", "sensor_height"):
            if getattr(self, name) <= 0:
                raise ValueError(f"SimConfig: {name}={getattr(self, name)!r} must be > 0")
        if self.range_noise < 0:
            raise ValueError(f"SimConfig: range_noise={self.range_noise!r} must be >= 0")

    @property
    def grid(self) -> BEVGrid:
        """The input grid."""
        return BEVGrid(self.x_min, self.x_max, self.y_min, self.y_max, self.resolution)

    @property
    def num_future(self) -> int:
        """``T``: future steps per label."""
        return round(self.horizon / self.dt)

    @property
    def lidar(self) -> LidarSpec:
        return LidarSpec(
            beams=int(self.beams),
            fov_up=self.fov_up,
            fov_down=self.fov_down,
            azimuth_steps=int(self.azimuth_steps),
            max_range=self.max_range,
            range_noise=self.range_noise,
            dropout=self.dropout,
            sensor_height=self.sensor_height,
            elevations=(
                LIDAR_PRESETS[self.lidar_model]["elevations"]
                if self.lidar_model != "custom"
                else None
            ),
        )


def sim_config_hash(cfg: SimConfig) -> str:
    """Short sha256 of the config (and generator version): a key for a cache folder."""
    blob = json.dumps({"config": asdict(cfg), "generator": GENERATOR_VERSION}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:12]


@dataclass
class Timeline:
    """Simulation-step indices: frame t0s ``(F,)``, sweeps ``(F, S)`` and futures ``(F, T)``."""

    t0: np.ndarray
    sweeps: np.ndarray
    future: np.ndarray
    num_steps: int


def timeline(cfg: SimConfig) -> Timeline:
    sw, st, dtn = _steps("", cfg.sweep_dt), _steps("", cfg.frame_stride), _steps("", cfg.dt)
    t0 = (cfg.num_sweeps - 1) * sw + np.arange(cfg.frames_per_scene) * st
    sweeps = t0[:, None] - np.arange(cfg.num_sweeps)[None] * sw
    future = t0[:, None] + np.arange(1, cfg.num_future + 1)[None] * dtn
    return Timeline(t0, sweeps, future, int(future.max()) + 1)


def render_frames(
    cfg: SimConfig,
    world: World,
    peds: PedTracks,
    ego: np.ndarray,
    rng: np.random.Generator,
    scene_id: int = 0,
    cars: np.ndarray | None = None,
) -> list[RawFrame]:
    """Frames from a world, pedestrian tracks, ego poses ``(steps, 3)`` and the moving cars' boxes
    ``(steps, M, 6)`` (world frame; none if ``cars`` is None).

    Each sweep time is ray-cast once per scene and shared by every frame whose history holds it
    (with the default stride of 1 s and 5 sweeps at 0.1 s, sweeps are not shared; with a stride
    below ``num_sweeps * sweep_dt`` they are).
    """
    tl = timeline(cfg)
    grid, spec = cfg.grid, cfg.lidar
    n = peds.radius.shape[0]
    if cars is None:
        cars = np.zeros((tl.num_steps, 0, 6))
    sweeps: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for s in np.unique(tl.sweeps):  # each sweep time once, shared across frames
        cyl, idx = peds.cylinders(int(s))
        boxes = np.concatenate([world.boxes, cars[int(s)]], 0)
        pts, cnt = render_sweep(spec, ego[s], boxes, cyl, rng)
        counts = np.zeros(n, np.int32)
        counts[idx] = cnt
        sweeps[int(s)] = (pts, counts)

    group_size = np.bincount(peds.leader, minlength=n)[peds.leader]
    frames = []
    for f, s0 in enumerate(tl.t0):
        e0 = ego[s0]
        parts = []
        for k, s in enumerate(tl.sweeps[f]):
            pw = sweeps[int(s)][0]
            xy = world_to_ego(pw[:, :2], e0)
            inside = grid.contains(xy)
            sweep_col = np.full((int(inside.sum()), 1), float(k))
            parts.append(np.concatenate([xy[inside], pw[inside, 2:3], sweep_col], 1))
        raw = np.concatenate(parts, 0)
        points = np.empty(raw.shape, np.float32)
        points[:, :3] = _dequantise(np.round(raw[:, :3] / POINT_QUANTUM))
        points[:, 3] = raw[:, 3]
        points = points[grid.contains(points[:, :2])]  # again: snapping can reach the border

        xy0 = world_to_ego(peds.xy[s0], e0)
        lab = np.flatnonzero(peds.alive[s0] & grid.contains(xy0))
        size = 2 * peds.radius[lab]
        heading = wrap_angle(peds.heading[s0, lab] - e0[2])
        gt_boxes = np.stack([xy0[lab, 0], xy0[lab, 1], heading, size, size], -1)
        fut = world_to_ego(peds.xy[tl.future[f]][:, lab], e0)  # (T, N, 2)
        valid = peds.alive[tl.future[f]][:, lab]
        # behaviour bits, and occlusion by geometry: segment sensor -> centroid vs footprints
        beh = peds.behaviour[s0, lab].astype(np.uint8)
        beh = beh | np.where(group_size[lab] > 1, 4, 0).astype(np.uint8)
        sensor, cen = e0[:2], peds.xy[s0, lab]
        for bit, bx in (
            (B_BEHIND_PARKED, world.cars),
            (B_BEHIND_MOVING, cars[int(s0)]),
            (B_BEHIND_BUILDING, world.buildings),
        ):
            near = np.hypot(bx[:, 0] - sensor[0], bx[:, 1] - sensor[1]) < cfg.max_range + 30
            hit = segment_hits_boxes(sensor, cen, bx[near]).any(1)
            beh = beh | np.where(hit, bit, 0).astype(np.uint8)
        occ = np.concatenate(
            [
                np.concatenate([world.cars, np.full((len(world.cars), 1), OCC_PARKED)], 1),
                np.concatenate([cars[int(s0)], np.full((cars.shape[1], 1), OCC_MOVING)], 1),
            ],
            0,
        )
        occ[:, :6] = boxes_to_ego(occ[:, :6], e0)
        keep = (
            (occ[:, 0] > grid.x_min - 5)
            & (occ[:, 0] < grid.x_max + 5)
            & (occ[:, 1] > grid.y_min - 5)
            & (occ[:, 1] < grid.y_max + 5)
        )
        frame = RawFrame(
            points=points,
            map=rasterize_map(world, grid, e0, t=float(s0) * SIM_DT),
            gt_boxes=gt_boxes.astype(np.float32).reshape(-1, 5),
            gt_future=np.ascontiguousarray(fut.transpose(1, 0, 2), np.float32),
            gt_future_valid=np.ascontiguousarray(valid.T, bool),
            gt_num_points=sweeps[int(s0)][1][lab].astype(np.int32),
            meta={
                "scene_id": int(scene_id),
                "t0": round(float(s0) * SIM_DT, 6),
                "dataset": "simtown",
                "map_channels": list(MAP_CHANNELS),
                "grid": [grid.x_min, grid.x_max, grid.y_min, grid.y_max, grid.resolution],
                "ego_pose_world": [float(v) for v in e0],
            },
            extras={
                "behaviour": beh,
                "track_id": lab.astype(np.int32),
                "occluders": occ[keep].astype(np.float32).reshape(-1, 7),
            },
        )
        frame.validate(f"simtown scene {scene_id} frame {f}")
        frames.append(frame)
    return frames


def crowd_params(cfg: SimConfig) -> CrowdParams:
    """The agent knobs of ``cfg``."""
    return CrowdParams(
        num=cfg.num_pedestrians,
        crossing_prob=cfg.crossing_prob,
        standing_prob=cfg.standing_prob,
        jaywalk_prob=cfg.jaywalk_prob,
        group_prob=cfg.group_prob,
        spawn_rate=cfg.spawn_rate,
        num_cars=cfg.num_moving_cars,
    )


def simulate_world(cfg: SimConfig, seed: int):
    """World, pedestrian tracks, ego poses, moving-car boxes and the rng (in its post-simulation
    state) of scene ``seed``; :func:`simulate_scene` renders them."""
    rng = np.random.default_rng(seed)
    tl = timeline(cfg)
    t_end = (tl.num_steps - 1) * SIM_DT
    stopped = rng.random() < cfg.ego_stop_prob
    v = 0.0 if stopped else float(rng.uniform(*cfg.ego_speed))
    reach = max(cfg.max_range, cfg.x_max, -cfg.x_min, cfg.y_max, -cfg.y_min) + 10.0 + v * WARMUP
    active = (cfg.x_min - 10.0 - v * WARMUP, v * t_end + cfg.x_max + 10.0)
    y_active = max(cfg.y_max, -cfg.y_min) + 10.0
    world = make_world(
        rng,
        x_lo=-reach,
        x_hi=v * t_end + reach,
        num_parked_cars=cfg.num_parked_cars,
        crosswalk_range=(cfg.x_min + 8.0, max(v * t_end * 0.7, 0.0) + cfg.x_max - 8.0),
        cars_range=active,
        y_lim=reach,
        keep_clear=0.0,
    )
    peds, ego, cars = simulate_agents(
        world,
        rng,
        crowd_params(cfg),
        steps=tl.num_steps,
        region=(active[0], active[1], y_active),
        ego_start=(-v * WARMUP, -world.lane_width / 2),
        ego_cruise=v,
        warmup_steps=round(WARMUP / SIM_DT),
    )
    return world, peds, ego, cars, rng


def simulate_scene(cfg: SimConfig, seed: int) -> list[RawFrame]:
    """The ``frames_per_scene`` frames of scene ``seed``; a pure function of ``(cfg, seed)``."""
    world, peds, ego, cars, rng = simulate_world(cfg, seed)
    return render_frames(cfg, world, peds, ego, rng, scene_id=seed, cars=cars)


# ----------------------------------------------------------------------------- files


def _dequantise(q: np.ndarray) -> np.ndarray:
    """Quantised coordinates (integers, any dtype) to float32 metres; the one formula used both
    when simulating and when loading, so a cached scene round-trips bit for bit."""
    return (q.astype(np.float64) * POINT_QUANTUM).astype(np.float32)


def _pack(frames: list[RawFrame]) -> dict[str, np.ndarray]:
    def offsets(sizes: list[int]) -> np.ndarray:
        return np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)

    return {
        "format": np.array(FILE_FORMAT, np.int64),
        "meta": np.array(json.dumps([f.meta for f in frames], sort_keys=True)),
        "points": _pack_points(np.concatenate([f.points for f in frames], 0)),
        "points_sweep": np.concatenate([f.points[:, 3] for f in frames]).astype(np.uint8),
        "points_offsets": offsets([f.points.shape[0] for f in frames]),
        "map": np.stack([f.map for f in frames], 0),
        "gt_boxes": np.concatenate([f.gt_boxes for f in frames], 0),
        "gt_future": np.concatenate([f.gt_future for f in frames], 0),
        "gt_future_valid": np.concatenate([f.gt_future_valid for f in frames], 0),
        "gt_num_points": np.concatenate([f.gt_num_points for f in frames], 0),
        "actor_offsets": offsets([f.gt_boxes.shape[0] for f in frames]),
        "behaviour": np.concatenate([f.extras["behaviour"] for f in frames]).astype(np.uint8),
        "track_id": np.concatenate([f.extras["track_id"] for f in frames]).astype(np.int32),
        "occluders": np.concatenate([f.extras["occluders"] for f in frames], 0).astype(np.float32),
        "occluder_offsets": offsets([f.extras["occluders"].shape[0] for f in frames]),
    }


def _pack_points(points: np.ndarray) -> np.ndarray:
    """``(P, 3)`` int16 multiples of :data:`POINT_QUANTUM` when exact, else float32 x, y, z."""
    q = np.round(points[:, :3].astype(np.float64) / POINT_QUANTUM)
    if q.size and (np.abs(q).max() > 32767 or not np.array_equal(_dequantise(q), points[:, :3])):
        return np.ascontiguousarray(points[:, :3], np.float32)
    return q.astype(np.int16)


def save_scene(frames: list[RawFrame], path: Path) -> None:
    """Write ``frames`` to ``path`` atomically as a byte-reproducible compressed ``.npz``.

    The archive is written to a hidden ``.<name>.tmp-<pid>`` file in the same folder (which no
    ``scene_*.npz`` glob matches) and renamed into place; zip timestamps are fixed.
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as zf:
            for key, arr in _pack(frames).items():
                info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
                info.compress_type = zipfile.ZIP_DEFLATED
                with zf.open(info, "w", force_zip64=True) as fh:
                    np.lib.format.write_array(fh, arr, allow_pickle=False)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


class DataFileError(ValueError):
    """A data file that cannot be used: truncated, corrupt, the wrong format, a malformed row.
    The message names the file (and the row) and says what to do; nothing is overwritten."""


def load_scene(path: str | os.PathLike[str]) -> list[RawFrame]:
    """Read a scene file written by :func:`write_split`; :class:`DataFileError` naming the file if it
    is truncated, corrupt or not a SimTown scene (the file is left in place for inspection)."""
    try:
        return _load_scene(Path(path))
    except DataFileError:
        raise
    except ValueError as e:
        raise DataFileError(
            f"{e}; kept for inspection: delete {path} to have it regenerated"
        ) from e


def _load_scene(path: Path) -> list[RawFrame]:
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in ("format", "meta", *_ARRAYS) if k not in z.files]
            if missing:
                raise ValueError(f"missing arrays {missing}")
            d = {k: z[k] for k in ("format", "meta", *_ARRAYS)}
    except (OSError, EOFError, KeyError, ValueError, zipfile.BadZipFile, zlib.error) as e:
        raise ValueError(
            f"{path}: not a readable SimTown scene file ({type(e).__name__}: {e})"
        ) from e
    fmt = d["format"]
    if fmt.shape != () or int(fmt) != FILE_FORMAT:
        raise ValueError(f"{path}: file format {fmt.tolist()}, expected {FILE_FORMAT}")
    try:
        metas = json.loads(str(d["meta"][()]))
        if not isinstance(metas, list):
            raise ValueError("meta is not a list of frame dicts")
    except (json.JSONDecodeError, ValueError, IndexError) as e:
        raise ValueError(f"{path}: meta is not valid JSON ({e})") from e
    po, ao = d["points_offsets"], d["actor_offsets"]
    nf = len(metas)
    checks = [
        (po.shape == (nf + 1,) and ao.shape == (nf + 1,), "offsets do not match the frame count"),
        (d["map"].ndim == 4 and d["map"].shape[0] == nf, "map is not (F, M, H, W)"),
        (bool(np.all(np.diff(po) >= 0)) and bool(np.all(np.diff(ao) >= 0)), "offsets decrease"),
        (d["points"].ndim == 2 and d["points"].shape[1] == 3, "points are not (P, 3)"),
        (d["points_sweep"].shape == d["points"].shape[:1], "points_sweep does not match points"),
        (po[-1] == d["points"].shape[0] if nf else True, "points_offsets do not cover points"),
        (ao[-1] == d["gt_boxes"].shape[0] if nf else True, "actor_offsets do not cover actors"),
        (d["behaviour"].shape == d["gt_num_points"].shape, "behaviour does not match actors"),
        (d["track_id"].shape == d["gt_num_points"].shape, "track_id does not match actors"),
        (d["occluder_offsets"].shape == (nf + 1,), "occluder_offsets do not match frames"),
    ]
    for ok, what in checks:
        if not ok:
            raise ValueError(f"{path}: {what}")
    xyz = d["points"]
    xyz = _dequantise(xyz) if xyz.dtype == np.int16 else xyz.astype(np.float32)
    points = np.concatenate([xyz, d["points_sweep"][:, None].astype(np.float32)], 1)
    oo = d["occluder_offsets"]
    frames = []
    for i in range(nf):
        a, b = int(ao[i]), int(ao[i + 1])
        frame = RawFrame(
            points=points[po[i] : po[i + 1]],
            map=d["map"][i],
            gt_boxes=d["gt_boxes"][a:b],
            gt_future=d["gt_future"][a:b],
            gt_future_valid=d["gt_future_valid"][a:b],
            gt_num_points=d["gt_num_points"][a:b],
            meta=metas[i],
            extras={
                "behaviour": d["behaviour"][a:b],
                "track_id": d["track_id"][a:b],
                "occluders": d["occluders"][oo[i] : oo[i + 1]],
            },
        )
        frame.validate(f"{path} frame {i}")
        frames.append(frame)
    return frames


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def scene_path(folder: Path, seed: int) -> Path:
    return Path(folder) / f"scene_{seed:06d}.npz"


def _write_job(job: tuple[dict[str, Any], str, int]) -> int:
    cfg_dict, path, seed = job
    save_scene(simulate_scene(SimConfig(**cfg_dict), seed), Path(path))
    return seed


def write_split(
    cfg: SimConfig,
    root: Path,
    split: str,
    seeds: list[int],
    workers: int = 1,
    progress: bool = True,
) -> Path:
    """Generate the scenes ``seeds`` into ``root/split/scene_{seed:06d}.npz`` and a manifest.

    Existing scene files are kept (resume after a kill); ``workers > 1`` uses a spawn-context
    process pool. ``manifest.json`` records the config, its hash, scene / frame / pedestrian
    counts and each file's sha256. Returns the split folder.
    """
    folder = Path(root) / split
    folder.mkdir(parents=True, exist_ok=True)
    seeds = [int(s) for s in seeds]
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"write_split: seeds for split {split!r} contain duplicates")
    todo = [s for s in seeds if not scene_path(folder, s).exists()]
    cfg_dict = asdict(cfg)
    jobs = [(cfg_dict, str(scene_path(folder, s)), s) for s in todo]
    bar = tqdm(
        total=len(seeds),
        initial=len(seeds) - len(todo),
        desc=f"simtown {split}",
        unit="scene",
        disable=not progress,
    )
    with bar:
        if workers > 1 and len(jobs) > 1:
            ctx = mp.get_context("spawn")
            with ctx.Pool(min(workers, len(jobs))) as pool:
                for _ in pool.imap_unordered(_write_job, jobs):
                    bar.update(1)
        else:
            for job in jobs:
                _write_job(job)
                bar.update(1)

    files, frames, peds = {}, 0, 0
    for s in seeds:
        p = scene_path(folder, s)
        try:
            with np.load(p, allow_pickle=False) as z:
                ao = z["actor_offsets"]
        except (OSError, EOFError, KeyError, ValueError, zipfile.BadZipFile, zlib.error) as e:
            raise DataFileError(
                f"{p}: not a readable SimTown scene file ({type(e).__name__}: {e}); kept for "
                f"inspection: delete it to have it regenerated"
            ) from e
        frames += len(ao) - 1
        peds += int(ao[-1])
        files[p.name] = _sha256(p)
    manifest = {
        "dataset": "simtown",
        "generator_version": GENERATOR_VERSION,
        "config": cfg_dict,
        "config_hash": sim_config_hash(cfg),
        "split": split,
        "scene_count": len(seeds),
        "frame_count": frames,
        "pedestrian_count": peds,
        "map_channels": list(MAP_CHANNELS),
        "files": files,
    }
    write_json_atomic(folder / "manifest.json", manifest)
    return folder


def write_json_atomic(path: Path, obj: Any) -> None:
    """Write ``obj`` as sorted JSON to ``path`` via a temp file and rename: a kill leaves the old
    file or the new one, never half of one."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=True) + "\n")
    os.replace(tmp, path)


__all__ = [
    "GENERATOR_VERSION",
    "DataFileError",
    "SimConfig",
    "load_scene",
    "render_frames",
    "save_scene",
    "sim_config_hash",
    "simulate_scene",
    "simulate_world",
    "timeline",
    "write_json_atomic",
    "write_split",
]
