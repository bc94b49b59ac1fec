"""SimTown scenes as a nuScenes-format database (``pedpnp-export-nuscenes``).

What :func:`write_database` writes under ``root``::

    <root>/<version>/{scene,sample,sample_data,sample_annotation,instance,category,attribute,
                      visibility,log,ego_pose,calibrated_sensor,sensor,map}.json
    <root>/samples/LIDAR_TOP/<logfile>__LIDAR_TOP__<timestamp>.pcd.bin   keyframe sweeps
    <root>/sweeps/LIDAR_TOP/<logfile>__LIDAR_TOP__<timestamp>.pcd.bin    the sweeps between them
    <root>/maps/<token>.png                                              semantic prior (empty)

Timeline (:func:`simtown_scene`). One scene per seed. A ``LIDAR_TOP`` sample_data at every
simulation step (0.1 s, i.e. 10 Hz where nuScenes has 20 Hz) from the first recorded step to the
last keyframe; a keyframe (``sample``) every 0.5 s from SimTown's first t0 to the end of the
simulated horizon, so every SimTown frame's future is annotated. A SimTown frame whose t0 is a
keyframe (``frame_stride`` a multiple of 0.5 s) is read back with ``keyframe_stride =
frame_stride / 0.5`` and ``sweep_stride = sweep_dt / 0.1``. SimTown's own sweep times are ray-cast
first and in SimTown's order, so they draw the same random numbers as
:func:`~pedpnp.data.simtown.simulate_scene`: their points are the SimTown frames' points.

Frames. SimTown's world is placed in the global frame by one rigid transform per scene
(:func:`scene_origin`: positive coordinates, a yaw). The ego pose is SimTown's (z = 0, yaw only);
``LIDAR_TOP`` sits ``sensor_height`` above the ego origin, yawed -90 deg as nuScenes' (sensor
x = ego right, y = ego forward). Quaternions are ``[w, x, y, z]``, translations global, metres.

Points: float32 ``x, y, z, intensity, ring`` in the sensor frame; intensity 0 (SimTown has no
reflectance), ring the beam index (from the point's elevation, which range noise keeps).

Labels: every pedestrian alive at a keyframe, category ``human.pedestrian.adult``: centre at half
its height, rotation its heading, ``size`` = (width, length, height) = (2r, 2r, h) as nuScenes;
attribute ``pedestrian.standing`` (SimTown's standing or waiting bit) else ``pedestrian.moving``;
visibility token ``"4"`` everywhere (camera visibility is not simulated); ``num_lidar_pts`` = the
keyframe sweep's points inside the box, faces included (the devkit's ``points_in_box``);
``num_radar_pts`` = 0. Tokens are md5 hex digests of readable keys (:func:`token`): an export is
deterministic.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pedpnp.core.geometry import world_to_ego, wrap_angle
from pedpnp.data.lidar import render_sweep
from pedpnp.data.simtown.agents import SIM_DT, PedTracks
from pedpnp.data.simtown.config import SimConfig
from pedpnp.data.simtown.generate import simulate_world, timeline
from pedpnp.data.types import B_STANDING, B_WAITING

from .tables import KEYFRAME_DT, LIDAR_CHANNEL

DEFAULT_VERSION = "v1.0-simtown"
CATEGORY = "human.pedestrian.adult"
LOCATION = "simtown"
#: ``LIDAR_TOP``'s yaw in the ego frame (nuScenes' mounting: sensor x = ego -y).
SENSOR_YAW = -math.pi / 2
#: Microseconds: the first scene's step 0, the gap between scenes, one simulation step.
TIMESTAMP0 = 1_600_000_000_000_000
SCENE_GAP_US = 1_000_000_000
STEP_US = round(SIM_DT * 1e6)
#: Simulation steps between keyframes.
KEY_STEPS = round(KEYFRAME_DT / SIM_DT)
ATTRIBUTES = {
    "pedestrian.moving": "The human is moving.",
    "pedestrian.standing": "The human is standing.",
    "pedestrian.sitting_lying_down": "The human is sitting or lying down.",
}
#: nuScenes' visibility table (token, level, description).
VISIBILITY = [
    (str(i + 1), f"v{lo}-{hi}", f"visibility of whole object is between {lo} and {hi}%")
    for i, (lo, hi) in enumerate([(0, 40), (40, 60), (60, 80), (80, 100)])
]
TABLE_NAMES = (
    "scene", "sample", "sample_data", "sample_annotation", "instance", "category", "attribute",
    "visibility", "log", "ego_pose", "calibrated_sensor", "sensor", "map",
)  # fmt: skip


def token(*key: object) -> str:
    """A 32-hex-digit token (nuScenes' format): the md5 of ``key``'s parts joined by ``/``."""
    return hashlib.md5("/".join(str(k) for k in key).encode()).hexdigest()


def instance_token(scene: str, track_id: int) -> str:
    """The instance token of SimTown pedestrian ``track_id`` of scene ``scene``."""
    return token("instance", scene, int(track_id))


def yaw_quaternion(yaw: np.ndarray | float) -> np.ndarray:
    """``(..., 4)`` ``[w, x, y, z]`` of rotations by ``yaw`` about +z."""
    half = np.asarray(yaw, np.float64) / 2
    zero = np.zeros_like(half)
    return np.stack([np.cos(half), zero, zero, np.sin(half)], -1)


def scene_origin(index: int) -> np.ndarray:
    """SimTown world -> global of the ``index``-th exported scene: ``(x, y, yaw)``."""
    return np.array([600.0 + 500.0 * index, 1200.0 + 100.0 * index, wrap_angle(0.4 + 1.1 * index)])


def compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """SE(2) poses ``a @ b`` (``(..., 3)`` x, y, yaw): ``b``, given in ``a``'s frame, in ``a``'s
    parent frame."""
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    x = a[..., 0] + c * b[..., 0] - s * b[..., 1]
    y = a[..., 1] + s * b[..., 0] + c * b[..., 1]
    return np.stack([x, y, wrap_angle(a[..., 2] + b[..., 2])], -1)


@dataclass
class ExportScene:
    """One scene on the nuScenes timeline. ``Q`` LiDAR steps, ``K`` keyframes, ``N`` pedestrians.

    ``steps (Q,)`` simulation steps of the sample_data (ascending), ``keyframes (K,)`` those that
    are samples, ``ego (Q, 3)`` global ego poses x, y, yaw, ``points`` ``Q`` arrays ``(P, 5)``
    float32 in the sensor frame; ``centre (K, N, 3)`` and ``heading (K, N)`` global boxes,
    ``size (N, 3)`` length, width, height, ``valid (K, N)`` annotated, ``standing (K, N)``,
    ``track_id (N,)`` SimTown's pedestrian index; ``origin`` world -> global (x, y, yaw).
    """

    name: str
    description: str
    steps: np.ndarray
    keyframes: np.ndarray
    ego: np.ndarray
    sensor_height: float
    points: list[np.ndarray]
    centre: np.ndarray
    heading: np.ndarray
    size: np.ndarray
    valid: np.ndarray
    standing: np.ndarray
    track_id: np.ndarray
    origin: np.ndarray


def sensor_points(
    world_xyz: np.ndarray, ego_pose: np.ndarray, sensor_height: float, elevations: np.ndarray
) -> np.ndarray:
    """World points ``(P, 3)`` of a sweep taken at ``ego_pose`` (x, y, yaw) as a ``.pcd.bin`` block
    ``(P, 5)`` float32 ``x, y, z, intensity, ring`` in the sensor frame (ring: nearest beam of
    ``elevations`` (degrees) to the point's elevation)."""
    ego_xy = world_to_ego(world_xyz[:, :2], ego_pose)
    xy = world_to_ego(ego_xy, np.array([0.0, 0.0, SENSOR_YAW]))
    z = world_xyz[:, 2] - sensor_height
    elev = np.degrees(np.arctan2(z, np.hypot(xy[:, 0], xy[:, 1])))
    ring = np.abs(elev[:, None] - np.asarray(elevations)[None]).argmin(1)
    return np.stack([xy[:, 0], xy[:, 1], z, np.zeros_like(z), ring], 1).astype(np.float32)


def _render(
    cfg: SimConfig, seed: int, steps: np.ndarray
) -> tuple[PedTracks, np.ndarray, list[np.ndarray]]:
    """SimTown's pedestrian tracks and ego poses ``(steps, 3)`` of scene ``seed`` and its
    sensor-frame sweeps at ``steps``.

    SimTown's own sweep times are ray-cast first, ascending (as ``render_frames`` does), then the
    other steps: the shared random stream gives SimTown's points at SimTown's times."""
    world, peds, ego, cars, rng = simulate_world(cfg, seed)
    own = np.unique(timeline(cfg).sweeps)
    order = np.concatenate([own, np.setdiff1d(steps, own)])
    spec, elev = cfg.lidar, cfg.lidar.beam_elevations()
    sweeps: dict[int, np.ndarray] = {}
    for s in order.tolist():
        cyl, _ = peds.cylinders(s)
        boxes = np.concatenate([world.boxes, cars[s]], 0)
        pts, _ = render_sweep(spec, ego[s], boxes, cyl, rng)
        sweeps[s] = sensor_points(pts, ego[s], spec.sensor_height, elev)
    return peds, ego, [sweeps[s] for s in steps.tolist()]


def simtown_scene(cfg: SimConfig, seed: int, index: int = 0) -> ExportScene:
    """SimTown scene ``seed`` on the nuScenes timeline (module docstring), the ``index``-th of the
    export (its :func:`scene_origin` and timestamps)."""
    tl = timeline(cfg)
    keyframes = np.arange(int(tl.t0[0]), tl.num_steps, KEY_STEPS)
    steps = np.arange(int(keyframes[-1]) + 1)
    peds, ego, points = _render(cfg, seed, steps)
    origin = scene_origin(index)
    keep = np.flatnonzero(peds.alive[keyframes].any(0))
    xy = peds.xy[keyframes][:, keep]
    c, s = np.cos(origin[2]), np.sin(origin[2])
    gx = origin[0] + c * xy[..., 0] - s * xy[..., 1]
    gy = origin[1] + s * xy[..., 0] + c * xy[..., 1]
    height = peds.height[keep].astype(np.float64)
    gz = np.broadcast_to(height / 2, gx.shape)
    diameter = 2 * peds.radius[keep].astype(np.float64)
    still = (peds.behaviour[keyframes][:, keep] & (B_STANDING | B_WAITING)) != 0
    return ExportScene(
        name=f"scene-{seed:04d}",
        description=f"SimTown seed {seed}",
        steps=steps,
        keyframes=keyframes,
        ego=compose(origin, ego[steps]),
        sensor_height=float(cfg.sensor_height),
        points=points,
        centre=np.stack([gx, gy, gz], -1),
        heading=wrap_angle(peds.heading[keyframes][:, keep] + origin[2]),
        size=np.stack([diameter, diameter, height], -1),
        valid=peds.alive[keyframes][:, keep],
        standing=still,
        track_id=keep,
        origin=origin,
    )


def count_in_boxes(
    points: np.ndarray, centre: np.ndarray, heading: np.ndarray, size: np.ndarray
) -> np.ndarray:
    """``(N,)`` points ``(P, 3)`` inside each yawed box (``centre (N, 3)``, ``heading (N,)``,
    ``size (N, 3)`` length, width, height; one frame for all), faces included."""
    d = points[None, :, :] - centre[:, None, :]
    c, s = np.cos(heading)[:, None], np.sin(heading)[:, None]
    lx, ly = d[..., 0] * c + d[..., 1] * s, -d[..., 0] * s + d[..., 1] * c
    half = size / 2
    inside = (
        (np.abs(lx) <= half[:, None, 0])
        & (np.abs(ly) <= half[:, None, 1])
        & (np.abs(d[..., 2]) <= half[:, None, 2])
    )
    return inside.sum(1)


def _keyframe_counts(sc: ExportScene) -> np.ndarray:
    """``(K, N)`` ``num_lidar_pts``: the keyframe sweep's points in each box, counted in the ego
    frame of that sweep from the float32 sensor points as written."""
    out = np.zeros(sc.valid.shape, np.int64)
    for k, step in enumerate(sc.keyframes.tolist()):
        q = int(np.searchsorted(sc.steps, step))
        pts = sc.points[q][:, :3].astype(np.float64)
        ego = sc.ego[q]
        xy = world_to_ego(pts[:, :2], np.array([0.0, 0.0, -SENSOR_YAW]))
        ego_pts = np.concatenate([xy, pts[:, 2:3] + sc.sensor_height], 1)
        cen = sc.centre[k, :, :2]
        reach = np.hypot(xy[:, 0], xy[:, 1]).max(initial=0.0) + np.hypot(*sc.size[:, :2].T)
        near = sc.valid[k] & (np.hypot(*(cen - ego[:2]).T) <= reach)
        box_xy = world_to_ego(cen[near], ego)
        box = np.concatenate([box_xy, sc.centre[k, near, 2:3]], 1)
        out[k, near] = count_in_boxes(ego_pts, box, sc.heading[k, near] - ego[2], sc.size[near])
    return out


def _static_tables() -> dict[str, list[dict[str, Any]]]:
    """The tables that do not depend on the scenes: category, attribute, visibility, sensor."""
    t: dict[str, list[dict[str, Any]]] = {name: [] for name in TABLE_NAMES}
    t["category"] = [
        {"token": token("category", CATEGORY), "name": CATEGORY,
         "description": "Adult subcategory (SimTown pedestrian).", "index": 2}
    ]  # fmt: skip
    t["attribute"] = [
        {"token": token("attribute", n), "name": n, "description": d} for n, d in ATTRIBUTES.items()
    ]
    t["visibility"] = [{"token": k, "level": lv, "description": d} for k, lv, d in VISIBILITY]
    t["sensor"] = [
        {"token": token("sensor", LIDAR_CHANNEL), "channel": LIDAR_CHANNEL, "modality": "lidar"}
    ]
    return t


def _add_lidar(t: dict[str, list], root: Path, sc: ExportScene, ts: np.ndarray, log: str) -> None:
    """The scene's calibrated sensor, ego poses and LIDAR_TOP sample_data; writes the blobs."""
    cs = token("calibrated_sensor", sc.name)
    t["calibrated_sensor"].append(
        {"token": cs, "sensor_token": token("sensor", LIDAR_CHANNEL),
         "translation": [0.0, 0.0, sc.sensor_height],
         "rotation": yaw_quaternion(SENSOR_YAW).tolist(), "camera_intrinsic": []}
    )  # fmt: skip
    is_key = np.isin(sc.steps, sc.keyframes)
    sample_of = np.searchsorted(sc.keyframes, sc.steps)  # a sweep belongs to the next keyframe
    sd = [token("sample_data", sc.name, s) for s in sc.steps.tolist()]
    rot = yaw_quaternion(sc.ego[:, 2]).tolist()
    for q, step in enumerate(sc.steps.tolist()):
        key = bool(is_key[q])
        folder = "samples" if key else "sweeps"
        fname = f"{folder}/{LIDAR_CHANNEL}/{log}__{LIDAR_CHANNEL}__{ts[q]}.pcd.bin"
        np.ascontiguousarray(sc.points[q], np.float32).tofile(root / fname)
        ep = token("ego_pose", sc.name, step)
        t["ego_pose"].append(
            {"token": ep, "timestamp": int(ts[q]),
             "translation": [float(sc.ego[q, 0]), float(sc.ego[q, 1]), 0.0], "rotation": rot[q]}
        )  # fmt: skip
        t["sample_data"].append(
            {"token": sd[q], "sample_token": token("sample", sc.name, int(sample_of[q])),
             "ego_pose_token": ep, "calibrated_sensor_token": cs, "timestamp": int(ts[q]),
             "fileformat": "pcd", "is_key_frame": key, "height": 0, "width": 0,
             "filename": fname, "prev": sd[q - 1] if q else "",
             "next": sd[q + 1] if q + 1 < len(sd) else ""}
        )  # fmt: skip


def _add_annotations(t: dict[str, list], sc: ExportScene) -> None:
    """The scene's instances and sample_annotations (chained per instance over keyframes)."""
    counts = _keyframe_counts(sc)
    rot = yaw_quaternion(sc.heading)
    wlh = sc.size[:, [1, 0, 2]]  # nuScenes: width, length, height
    attr = [token("attribute", "pedestrian.moving"), token("attribute", "pedestrian.standing")]
    for n, tid in enumerate(sc.track_id.tolist()):
        inst = instance_token(sc.name, tid)
        ks = np.flatnonzero(sc.valid[:, n]).tolist()
        toks = [token("sample_annotation", sc.name, tid, k) for k in ks]
        t["instance"].append(
            {"token": inst, "category_token": token("category", CATEGORY),
             "nbr_annotations": len(ks), "first_annotation_token": toks[0],
             "last_annotation_token": toks[-1]}
        )  # fmt: skip
        for j, k in enumerate(ks):
            t["sample_annotation"].append(
                {"token": toks[j], "sample_token": token("sample", sc.name, k),
                 "instance_token": inst, "visibility_token": "4",
                 "attribute_tokens": [attr[int(sc.standing[k, n])]],
                 "translation": sc.centre[k, n].tolist(), "size": wlh[n].tolist(),
                 "rotation": rot[k, n].tolist(), "prev": toks[j - 1] if j else "",
                 "next": toks[j + 1] if j + 1 < len(toks) else "",
                 "num_lidar_pts": int(counts[k, n]), "num_radar_pts": 0}
            )  # fmt: skip


def _add_scene(t: dict[str, list], root: Path, sc: ExportScene, index: int) -> None:
    """All rows of one scene (and its sweep files)."""
    ts = TIMESTAMP0 + index * SCENE_GAP_US + sc.steps.astype(np.int64) * STEP_US
    log_tok, log = token("log", sc.name), f"simtown-{sc.name}"
    t["log"].append(
        {"token": log_tok, "logfile": log, "vehicle": "simtown", "date_captured": "2020-09-13",
         "location": LOCATION}
    )  # fmt: skip
    samples = [token("sample", sc.name, k) for k in range(len(sc.keyframes))]
    t["scene"].append(
        {"token": token("scene", sc.name), "name": sc.name, "description": sc.description,
         "log_token": log_tok, "nbr_samples": len(samples), "first_sample_token": samples[0],
         "last_sample_token": samples[-1]}
    )  # fmt: skip
    key_ts = ts[np.searchsorted(sc.steps, sc.keyframes)]
    nxt = [*samples[1:], ""]
    for k, s in enumerate(samples):
        t["sample"].append(
            {"token": s, "timestamp": int(key_ts[k]), "scene_token": token("scene", sc.name),
             "prev": samples[k - 1] if k else "", "next": nxt[k]}
        )  # fmt: skip
    _add_lidar(t, root, sc, ts, log)
    _add_annotations(t, sc)


def write_database(
    root: str | Path, scenes: Iterable[ExportScene], version: str = DEFAULT_VERSION
) -> dict[str, int]:
    """Write ``scenes`` (consumed one at a time) as a nuScenes database under ``root``; returns the
    row count of each table. ``FileExistsError`` if ``root/version`` exists."""
    root = Path(root)
    folder = root / version
    if folder.exists():
        raise FileExistsError(f"{folder}: already exists; export into a new folder or version")
    for sub in (folder, root / "samples" / LIDAR_CHANNEL, root / "sweeps" / LIDAR_CHANNEL):
        sub.mkdir(parents=True, exist_ok=True)
    t = _static_tables()
    for index, sc in enumerate(scenes):
        _add_scene(t, root, sc, index)
    map_tok = token("map", LOCATION)
    mask = Path("maps") / f"{map_tok}.png"
    t["map"] = [
        {"token": map_tok, "log_tokens": [r["token"] for r in t["log"]],
         "category": "semantic_prior", "filename": mask.as_posix()}
    ]  # fmt: skip
    (root / "maps").mkdir(exist_ok=True)
    _write_empty_mask(root / mask)
    for name, rows in t.items():
        (folder / f"{name}.json").write_text(json.dumps(rows))
    return {name: len(rows) for name, rows in t.items()}


def _write_empty_mask(path: Path) -> None:
    """A 1 x 1 black PNG: the devkit opens each ``map`` record's mask file; SimTown has none."""
    from PIL import Image  # pillow comes with matplotlib

    Image.fromarray(np.zeros((1, 1), np.uint8)).save(path)


def export_simtown(
    root: str | Path,
    cfg: SimConfig | None = None,
    seeds: Iterable[int] = (0,),
    version: str = DEFAULT_VERSION,
) -> dict[str, int]:
    """Simulate SimTown scenes ``seeds`` (config ``cfg``, default :class:`SimConfig`) and write them
    as one nuScenes database under ``root`` (:func:`write_database`)."""
    cfg = cfg or SimConfig()
    scenes = (simtown_scene(cfg, int(seed), i) for i, seed in enumerate(seeds))
    return write_database(root, scenes, version)


__all__ = [
    "DEFAULT_VERSION",
    "ExportScene",
    "count_in_boxes",
    "export_simtown",
    "instance_token",
    "scene_origin",
    "sensor_points",
    "simtown_scene",
    "token",
    "write_database",
    "yaw_quaternion",
]
