"""nuScenes keyframes as :class:`~pedpnp.data.types.RawFrame` s.

Frames. One frame per keyframe (``sample``, 2 Hz) of every scene of a split, every
``keyframe_stride``-th. Coordinates follow docs/design.md: the t0 ego frame is the ego pose of the
keyframe's ``LIDAR_TOP`` sample_data (nuScenes' ego frame is already x forward, y left, z up, origin
at the rear axle on the ground). Quaternions are ``[w, x, y, z]``.

LiDAR. Sweep 0 is the keyframe's ``LIDAR_TOP`` file, sweep ``s`` the ``s * sweep_stride``-th one
before it along ``sample_data.prev`` (20 Hz; fewer at a scene's start, their channels stay empty).
A ``prev`` naming a sample_data that the table lacks (a truncated database) ends the chain the same
way, with one warning per scene naming the records.
A ``.pcd.bin`` holds float32 ``x, y, z, intensity, ring`` per point (sensor frame). Points within
``min_point_range`` metres of the sensor in x-y (the car's own roof) are dropped; the rest go
sensor -> ego at the sweep's time (calibrated_sensor) -> global (the sweep's ego_pose) -> t0 ego
(inverse keyframe ego_pose): ego-motion compensation. Points outside the input grid are dropped.

Labels. Pedestrians are annotations whose instance's category matches
``pedestrian_categories`` (glob patterns, default ``human.pedestrian.*``) and whose centre lies in
the input grid at t0. ``gt_boxes``: centre, heading (the box's x axis in
the t0 ego frame), length (``size[1]``), width (``size[0]``; nuScenes sizes are w, l, h).
``gt_future[j]`` is the instance's annotated centre at keyframe ``t0 + (j + 1) * dt / 0.5 s``
in the t0 ego frame; ``gt_future_valid`` is False where that keyframe has no annotation of the
instance (track ended, or the scene did), and an invalid step repeats the last valid position.
``gt_num_points`` is the annotation's ``num_lidar_pts``; where it has none (absent or -1, as
Lyft's tables) it is counted: the points of the t0 sweep (all of them, sensor -> global) inside the
annotation's 3D box (:func:`~pedpnp.data.nuscenes.tables.points_in_box`, the devkit's rule). Scene occupancy targets are rasterised
from the futures by :class:`~pedpnp.data.datamodule.FrameDataset` on the scene grid (input grid at
``scene_stride`` x its cell: 200 x 200 at 0.4 m at ``scale=paper``).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from pedpnp.core.geometry import BEVGrid, Rigid, quaternion_to_matrix, wrap_angle
from pedpnp.data.cache import quantise_points
from pedpnp.data.types import RawFrame

from .maps import MAP_CHANNELS, MapExpansion
from .tables import (
    LIDAR_CHANNEL,
    UNKNOWN_POINTS,
    NuScenesDB,
    NuScenesError,
    points_in_box,
    read_lidar,
)

log = logging.getLogger(__name__)


def _keyframes(db: NuScenesDB, scene_name: str) -> tuple[list[dict], list[dict]]:
    """The scene's samples, in order, and the ``LIDAR_TOP`` keyframe sample_data of each."""
    scene = db.scenes[scene_name]
    samples = db.scene_samples.get(scene["token"], [])
    if not samples:
        raise NuScenesError(f"{db.folder / 'sample.json'}: scene {scene_name} has no samples")
    kf = []
    for s in samples:
        if s["token"] not in db.keyframe_lidar:
            raise NuScenesError(
                f"{db.folder / 'sample_data.json'}: sample {s['token']} of {scene_name} has no "
                f"{LIDAR_CHANNEL} keyframe"
            )
        kf.append(db.keyframe_lidar[s["token"]])
    return samples, kf


@dataclass
class _Tracks:
    """Pedestrian tracks over a scene's K keyframes and P instances (sorted by token): centres
    ``(K, P, 3)``, rotations ``(K, P, 4)``, sizes ``(K, P, 3)``, point counts and validity
    ``(K, P)`` (``npts`` is :data:`UNKNOWN_POINTS` where the annotation has none), and the
    annotation records ``(K, P)`` (None where invalid)."""

    pos: np.ndarray
    quat: np.ndarray
    size: np.ndarray
    npts: np.ndarray
    valid: np.ndarray
    records: np.ndarray


def _pedestrian_tracks(db: NuScenesDB, samples: list[dict]) -> _Tracks:
    """The :class:`_Tracks` of the pedestrian annotations of ``samples``."""
    index = {s["token"]: k for k, s in enumerate(samples)}
    anns = [a for s in samples for a in db.pedestrians.get(s["token"], [])]
    inst = sorted({a["instance_token"] for a in anns})
    ii = {t: i for i, t in enumerate(inst)}
    K, P = len(samples), len(inst)
    pos, quat = np.zeros((K, P, 3)), np.tile([1.0, 0, 0, 0], (K, P, 1))
    size, npts, valid = np.zeros((K, P, 3)), np.zeros((K, P), np.int64), np.zeros((K, P), bool)
    records = np.full((K, P), None, object)
    if anns:
        k = np.array([index[a["sample_token"]] for a in anns])
        i = np.array([ii[a["instance_token"]] for a in anns])
        pos[k, i] = np.array([a["translation"] for a in anns], float)
        quat[k, i] = np.array([a["rotation"] for a in anns], float)
        size[k, i] = np.array([a["size"] for a in anns], float)
        raw = [a.get("num_lidar_pts") for a in anns]
        npts[k, i] = np.array([UNKNOWN_POINTS if n is None else n for n in raw], np.int64)
        npts[npts < 0] = UNKNOWN_POINTS
        valid[k, i] = True
        for kk, jj, a in zip(k, i, anns, strict=True):
            records[kk, jj] = a
    return _Tracks(pos, quat, size, npts, valid, records)


def _keyframe_points(
    db: NuScenesDB,
    keyframe: dict,
    e0: Rigid,
    grid: BEVGrid,
    num_sweeps: int,
    sweep_stride: int,
    min_point_range: float,
    dangling: list[tuple[str, str]] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Points ``(P, 4)`` of a keyframe's sweeps: each sweep sensor -> ego(t_s) -> global -> ego(t0),
    one matrix per sweep; inside the grid, snapped. Also every point of the t0 sweep in the global
    frame ``(P0, 3)`` (for counting points in boxes)."""
    parts, t0_global = [], np.zeros((0, 3))
    for s, sd in enumerate(db.sweep_chain(keyframe, num_sweeps, sweep_stride, dangling)):
        raw = read_lidar(db.root / sd["filename"], f"sample_data {sd['token']}")
        to_global = db.ego(sd) @ db.sensor(sd)
        if s == 0:
            t0_global = to_global.apply(raw[:, :3].astype(np.float64))
        raw = raw[np.hypot(raw[:, 0], raw[:, 1]) >= min_point_range]
        xyz = (e0.inverse() @ to_global).apply(raw[:, :3].astype(np.float64))
        xyz = xyz[grid.contains(xyz[:, :2])]
        parts.append(np.concatenate([xyz, np.full((len(xyz), 1), float(s))], 1))
    points = quantise_points(np.concatenate(parts, 0))
    return points[grid.contains(points[:, :2])], t0_global


def _num_points(tr: _Tracks, k: int, lab: np.ndarray, t0_global: np.ndarray) -> np.ndarray:
    """``(N,)`` LiDAR counts of the labelled actors ``lab`` at keyframe ``k``: the annotation's
    ``num_lidar_pts``, else the t0 sweep's points inside its box."""
    out = tr.npts[k, lab].copy()
    for j in np.flatnonzero(out == UNKNOWN_POINTS):
        out[j] = points_in_box(t0_global, tr.records[k, lab[j]])
    return out


def _keyframe_labels(
    tr: _Tracks, k: int, e0: Rigid, grid: BEVGrid, steps: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Labels at keyframe ``k``: instance indices ``(N,)``, boxes ``(N, 5)``, futures ``(N, T, 2)``
    (the annotation at keyframe ``k + step``, else the last valid position) and validity ``(T, N)``."""
    K, num_future = tr.valid.shape[0], len(steps)
    pos = tr.pos
    cand = np.flatnonzero(tr.valid[k])
    c0 = e0.apply_inverse(pos[k, cand])
    lab = cand[grid.contains(c0[:, :2])]
    c0 = e0.apply_inverse(pos[k, lab])
    forward = quaternion_to_matrix(tr.quat[k, lab])[..., 0] @ e0.R  # box x axis in the ego frame
    heading = np.arctan2(forward[:, 1], forward[:, 0])
    boxes = np.stack(
        [c0[:, 0], c0[:, 1], wrap_angle(heading), tr.size[k, lab, 1], tr.size[k, lab, 0]], -1
    )
    fk = k + steps
    inb = fk < K
    fkc = np.minimum(fk, K - 1)
    fv = tr.valid[fkc][:, lab] & inb[:, None]  # (T, N)
    track = np.concatenate([pos[k, lab][None], pos[fkc][:, lab]], 0)  # (T + 1, N, 3)
    last = np.maximum.accumulate(np.where(fv, np.arange(1, num_future + 1)[:, None], 0), 0)
    filled = np.take_along_axis(track, last[..., None], 0)  # (T, N, 3)
    fut = e0.apply_inverse(filled)[..., :2].transpose(1, 0, 2)
    return lab, boxes, fut, fv


def scene_frames(
    db: NuScenesDB,
    scene_name: str,
    grid: BEVGrid,
    num_sweeps: int,
    num_future: int,
    future_step: int = 1,
    keyframe_stride: int = 1,
    sweep_stride: int = 1,
    min_point_range: float = 1.0,
    map_expansion: MapExpansion | None = None,
    scene_id: int = 0,
) -> list[RawFrame]:
    """The frames of one scene (see the module docstring); ``future_step`` keyframes per future
    step (``dt / 0.5 s``). Shapes follow :class:`~pedpnp.data.types.RawFrame`. A record whose
    values cannot be used (a wrong type or shape) is a :class:`NuScenesError` naming the scene."""
    try:
        return _scene_frames(
            db, scene_name, grid, num_sweeps, num_future, future_step, keyframe_stride,
            sweep_stride, min_point_range, map_expansion, scene_id,
        )  # fmt: skip
    except NuScenesError:
        raise
    except (KeyError, TypeError, ValueError, IndexError) as e:
        raise NuScenesError(
            f"{db.folder}: scene {scene_name}: a malformed record in its tables "
            f"({type(e).__name__}: {e})"
        ) from e


def _scene_frames(
    db: NuScenesDB,
    scene_name: str,
    grid: BEVGrid,
    num_sweeps: int,
    num_future: int,
    future_step: int,
    keyframe_stride: int,
    sweep_stride: int,
    min_point_range: float,
    map_expansion: MapExpansion | None,
    scene_id: int,
) -> list[RawFrame]:
    """:func:`scene_frames` without the error wrapping."""
    samples, kf = _keyframes(db, scene_name)
    tracks = _pedestrian_tracks(db, samples)
    steps = np.arange(1, num_future + 1) * future_step
    t_first = samples[0]["timestamp"]
    frames: list[RawFrame] = []
    dangling: list[tuple[str, str]] = []
    for k in range(0, len(samples), keyframe_stride):
        e0 = db.ego(kf[k])
        points, t0_global = _keyframe_points(
            db, kf[k], e0, grid, num_sweeps, sweep_stride, min_point_range, dangling
        )
        lab, boxes, fut, fv = _keyframe_labels(tracks, k, e0, grid, steps)
        yaw0 = float(np.arctan2(e0.R[1, 0], e0.R[0, 0]))
        frame = RawFrame(
            points=points,
            map=(
                map_expansion.rasterize(e0, grid)
                if map_expansion is not None
                else np.zeros((len(MAP_CHANNELS), *grid.shape), np.uint8)
            ),
            gt_boxes=boxes.reshape(-1, 5).astype(np.float32),
            gt_future=np.ascontiguousarray(fut.reshape(len(lab), num_future, 2), np.float32),
            gt_future_valid=np.ascontiguousarray(fv.T, bool),
            gt_num_points=_num_points(tracks, k, lab, t0_global).astype(np.int32),
            meta={
                "scene_id": int(scene_id),
                "t0": round((samples[k]["timestamp"] - t_first) * 1e-6, 6),
                "t0_step": int(k),
                "dataset": "nuscenes",
                "source": scene_name,
                "sample_token": samples[k]["token"],
                "map_channels": list(MAP_CHANNELS),
                "map_available": map_expansion is not None,
                "grid": [grid.x_min, grid.x_max, grid.y_min, grid.y_max, grid.resolution],
                "ego_pose_world": [float(e0.t[0]), float(e0.t[1]), yaw0],
            },
            extras={
                "behaviour": np.zeros(len(lab), np.uint8),
                "track_id": lab.astype(np.int32),
                "occluders": np.zeros((0, 7), np.float32),
            },
        )
        frame.validate(f"nuscenes {scene_name} keyframe {k}")
        frames.append(frame)
    if dangling:
        missing = sorted({p for _, p in dangling})
        log.warning(
            "%s: scene %s: the sweep chain (prev) of %d sample_data points at sample_data not in "
            "the table (%s, e.g. prev of %s); those frames have fewer sweeps",
            db.folder / "sample_data.json",
            scene_name,
            len(set(dangling)),
            ", ".join(missing[:3]) + (f" and {len(missing) - 3} more" if len(missing) > 3 else ""),
            dangling[0][0],
        )
    return frames
