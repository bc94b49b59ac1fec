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
after a pedestrian despawned are invalid and repeat its last position. ``gt_velocity``: the
displacement over the simulation step before t0 divided by ``SIM_DT``, rotated into the t0 ego
frame (NaN for a pedestrian not alive one step before t0, or at the first simulated step).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pedpnp.core.geometry import boxes_to_ego, world_to_ego, wrap_angle
from pedpnp.data.cache import DataFileError, SceneJob, load_scene, quantise, save_scene
from pedpnp.data.cache import write_split as write_scenes
from pedpnp.data.lidar import render_sweep
from pedpnp.data.types import (
    B_BEHIND_BUILDING,
    B_BEHIND_MOVING,
    B_BEHIND_PARKED,
    B_GROUP,
    OCC_MOVING,
    OCC_PARKED,
    RawFrame,
)

from .agents import SIM_DT, CrowdParams, PedTracks, simulate_agents
from .config import GENERATOR_VERSION, SimConfig, sim_config_hash, sim_steps
from .world import MAP_CHANNELS, World, make_world, rasterize_map, segment_hits_boxes

#: Seconds of crowd and traffic simulation before the first recorded step (see ``simulate_agents``).
WARMUP = 8.0


@dataclass
class Timeline:
    """Simulation-step indices: frame t0s ``(F,)``, sweeps ``(F, S)`` and futures ``(F, T)``."""

    t0: np.ndarray
    sweeps: np.ndarray
    future: np.ndarray
    num_steps: int


def timeline(cfg: SimConfig) -> Timeline:
    sw, st, dtn = (sim_steps(n, getattr(cfg, n)) for n in ("sweep_dt", "frame_stride", "dt"))
    t0 = (cfg.num_sweeps - 1) * sw + np.arange(cfg.frames_per_scene) * st
    sweeps = t0[:, None] - np.arange(cfg.num_sweeps)[None] * sw
    future = t0[:, None] + np.arange(1, cfg.num_future + 1)[None] * dtn
    return Timeline(t0, sweeps, future, int(future.max()) + 1)


@dataclass
class _Render:
    """What every frame of a rendered scene shares: config, world, tracks, ego poses ``(steps,
    3)``, moving cars ``(steps, M, 6)``, the timeline, the sweeps by step and group sizes."""

    cfg: SimConfig
    world: World
    peds: PedTracks
    ego: np.ndarray
    cars: np.ndarray
    tl: Timeline
    sweeps: dict[int, tuple[np.ndarray, np.ndarray]]
    group_size: np.ndarray


def _render_sweeps(sc: _Render, rng: np.random.Generator) -> None:
    """Ray-cast each sweep time once into ``sc.sweeps`` (world points, per-pedestrian counts)."""
    n = sc.peds.radius.shape[0]
    for s in np.unique(sc.tl.sweeps):  # each sweep time once, shared across frames
        cyl, idx = sc.peds.cylinders(int(s))
        boxes = np.concatenate([sc.world.boxes, sc.cars[int(s)]], 0)
        pts, cnt = render_sweep(sc.cfg.lidar, sc.ego[s], boxes, cyl, rng)
        counts = np.zeros(n, np.int32)
        counts[idx] = cnt
        sc.sweeps[int(s)] = (pts, counts)


def _frame_points(sc: _Render, f: int, e0: np.ndarray) -> np.ndarray:
    """Frame ``f``'s points ``(P, 4)``: its sweeps in the t0 ego frame, inside the grid, snapped."""
    grid = sc.cfg.grid
    parts = []
    for k, s in enumerate(sc.tl.sweeps[f]):
        pw = sc.sweeps[int(s)][0]
        xy = world_to_ego(pw[:, :2], e0)
        inside = grid.contains(xy)
        sweep_col = np.full((int(inside.sum()), 1), float(k))
        parts.append(np.concatenate([xy[inside], pw[inside, 2:3], sweep_col], 1))
    raw = np.concatenate(parts, 0)
    points = np.empty(raw.shape, np.float32)
    points[:, :3] = quantise(raw[:, :3])
    points[:, 3] = raw[:, 3]
    return points[grid.contains(points[:, :2])]  # again: snapping can reach the border


def _behaviour(sc: _Render, s0: int, lab: np.ndarray) -> np.ndarray:
    """Behaviour bits ``(N,)`` of pedestrians ``lab`` at step ``s0``: the tracks' own, group, and
    occlusion by geometry (segment sensor -> centroid vs parked, moving, building footprints)."""
    peds, world = sc.peds, sc.world
    beh = peds.behaviour[s0, lab].astype(np.uint8)
    beh = beh | np.where(sc.group_size[lab] > 1, B_GROUP, 0).astype(np.uint8)
    sensor, cen = sc.ego[s0][:2], peds.xy[s0, lab]
    for bit, bx in (
        (B_BEHIND_PARKED, world.cars),
        (B_BEHIND_MOVING, sc.cars[int(s0)]),
        (B_BEHIND_BUILDING, world.buildings),
    ):
        near = np.hypot(bx[:, 0] - sensor[0], bx[:, 1] - sensor[1]) < sc.cfg.max_range + 30
        hit = segment_hits_boxes(sensor, cen, bx[near]).any(1)
        beh = beh | np.where(hit, bit, 0).astype(np.uint8)
    return beh


def _occluders(sc: _Render, s0: int, e0: np.ndarray) -> np.ndarray:
    """Parked and moving cars ``(K, 7)`` in the ego frame (kind last), within 5 m of the grid."""
    grid, world, cars = sc.cfg.grid, sc.world, sc.cars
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
    return occ[keep]


def _velocity(peds: PedTracks, s0: int, lab: np.ndarray, e0: np.ndarray) -> np.ndarray:
    """``(N, 2)`` float32 velocities (m/s) of pedestrians ``lab`` at step ``s0`` in the ego frame
    of pose ``e0``: the last simulation step's displacement / ``SIM_DT``; NaN without a past."""
    if s0 < 1:
        return np.full((lab.size, 2), np.nan, np.float32)
    now, before = world_to_ego(peds.xy[s0, lab], e0), world_to_ego(peds.xy[s0 - 1, lab], e0)
    v = (now - before) / SIM_DT
    v[~peds.alive[s0 - 1, lab]] = np.nan
    return v.astype(np.float32).reshape(-1, 2)


def _sim_frame(sc: _Render, f: int, scene_id: int) -> RawFrame:
    """Frame ``f`` of the scene (not yet validated)."""
    grid, peds, tl = sc.cfg.grid, sc.peds, sc.tl
    s0 = tl.t0[f]
    e0 = sc.ego[s0]
    xy0 = world_to_ego(peds.xy[s0], e0)
    lab = np.flatnonzero(peds.alive[s0] & grid.contains(xy0))
    size = 2 * peds.radius[lab]
    heading = wrap_angle(peds.heading[s0, lab] - e0[2])
    gt_boxes = np.stack([xy0[lab, 0], xy0[lab, 1], heading, size, size], -1)
    fut = world_to_ego(peds.xy[tl.future[f]][:, lab], e0)  # (T, N, 2)
    valid = peds.alive[tl.future[f]][:, lab]
    return RawFrame(
        gt_velocity=_velocity(peds, int(s0), lab, e0),
        points=_frame_points(sc, f, e0),
        map=rasterize_map(sc.world, grid, e0, t=float(s0) * SIM_DT),
        gt_boxes=gt_boxes.astype(np.float32).reshape(-1, 5),
        gt_future=np.ascontiguousarray(fut.transpose(1, 0, 2), np.float32),
        gt_future_valid=np.ascontiguousarray(valid.T, bool),
        gt_num_points=sc.sweeps[int(s0)][1][lab].astype(np.int32),
        meta={
            "scene_id": int(scene_id),
            "t0": round(float(s0) * SIM_DT, 6),
            "dataset": "simtown",
            "map_channels": list(MAP_CHANNELS),
            "grid": [grid.x_min, grid.x_max, grid.y_min, grid.y_max, grid.resolution],
            "ego_pose_world": [float(v) for v in e0],
        },
        extras={
            "behaviour": _behaviour(sc, s0, lab),
            "track_id": lab.astype(np.int32),
            "occluders": _occluders(sc, s0, e0).astype(np.float32).reshape(-1, 7),
        },
    )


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
    n = peds.radius.shape[0]
    if cars is None:
        cars = np.zeros((tl.num_steps, 0, 6))
    group_size = np.bincount(peds.leader, minlength=n)[peds.leader]
    sc = _Render(cfg, world, peds, ego, cars, tl, {}, group_size)
    _render_sweeps(sc, rng)
    frames = []
    for f in range(len(tl.t0)):
        frame = _sim_frame(sc, f, scene_id)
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


def scene_path(folder: Path, seed: int) -> Path:
    """The cache file of scene ``seed`` in a split folder."""
    return Path(folder) / f"scene_{seed:06d}.npz"


def simulate_scene_dict(cfg_dict: dict[str, Any], seed: int) -> list[RawFrame]:
    """:func:`simulate_scene` from a flat config dict (a picklable worker job)."""
    return simulate_scene(SimConfig(**cfg_dict), seed)


def write_split(
    cfg: SimConfig,
    root: Path,
    split: str,
    seeds: list[int],
    workers: int = 1,
    progress: bool = True,
) -> Path:
    """Generate the scenes ``seeds`` into ``root/split/scene_{seed:06d}.npz`` and a manifest
    (:func:`pedpnp.data.cache.write_split`: resume, ``workers`` processes, sha256 per file; the
    manifest records the config, its hash and the map channels). Returns the split folder."""
    seeds = [int(s) for s in seeds]
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"write_split: seeds for split {split!r} contain duplicates")
    cfg_dict = asdict(cfg)
    jobs = [
        SceneJob(scene_path(Path("."), s).name, simulate_scene_dict, (cfg_dict, s)) for s in seeds
    ]
    header = {
        "dataset": "simtown",
        "generator_version": GENERATOR_VERSION,
        "config": cfg_dict,
        "config_hash": sim_config_hash(cfg),
        "split": split,
        "map_channels": list(MAP_CHANNELS),
    }
    return write_scenes(
        Path(root) / split,
        jobs,
        header,
        workers=workers,
        progress=progress,
        desc=f"simtown {split}",
    )


__all__ = [
    "GENERATOR_VERSION",
    "WARMUP",
    "DataFileError",
    "SimConfig",
    "load_scene",
    "render_frames",
    "save_scene",
    "scene_path",
    "sim_config_hash",
    "simulate_scene",
    "simulate_world",
    "timeline",
    "write_split",
]
