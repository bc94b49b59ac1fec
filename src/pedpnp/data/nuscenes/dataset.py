"""nuScenes through the Frame contract (``data=nuscenes``): a small reader of the devkit's files.

Point ``data.root`` at a nuScenes copy and pick ``data.version`` (``v1.0-mini`` or
``v1.0-trainval``)::

    <root>/<version>/{scene,sample,sample_data,ego_pose,calibrated_sensor,sensor,
                      sample_annotation,instance,category,log}.json
    <root>/samples/LIDAR_TOP/*.pcd.bin       keyframe sweeps
    <root>/sweeps/LIDAR_TOP/*.pcd.bin        the sweeps between keyframes
    <root>/maps/expansion/<location>.json    map expansion v1.3 (optional)

Why no devkit: ``nuscenes-devkit`` 1.2.0 pins ``numpy<2`` and ``Shapely~=2.0.3``, which cannot
co-install with this project's pandas 3 (mlflow). Everything used here is plain JSON tables, a
float32 point file and map-expansion polygons, so this module reads them directly (tested on a
database the test fixture writes) and needs no extra dependency.

Frames. One frame per keyframe (``sample``, 2 Hz) of every scene of a split, every
``keyframe_stride``-th. Coordinates follow DESIGN.md: the t0 ego frame is the ego pose of the
keyframe's ``LIDAR_TOP`` sample_data (nuScenes' ego frame is already x forward, y left, z up, origin
at the rear axle on the ground). Quaternions are ``[w, x, y, z]``.

LiDAR. Sweep 0 is the keyframe's ``LIDAR_TOP`` file, sweep ``s`` the ``s * sweep_stride``-th one
before it along ``sample_data.prev`` (20 Hz; fewer at a scene's start, their channels stay empty).
A ``.pcd.bin`` holds float32 ``x, y, z, intensity, ring`` per point (sensor frame). Points within
``min_point_range`` metres of the sensor in x-y (the car's own roof) are dropped; the rest go
sensor -> ego at the sweep's time (calibrated_sensor) -> global (the sweep's ego_pose) -> t0 ego
(inverse keyframe ego_pose): ego-motion compensation. Points outside the input grid are dropped.

Labels. Pedestrians are annotations whose instance's category starts with ``human.pedestrian.``
and whose centre lies in the input grid at t0. ``gt_boxes``: centre, heading (the box's x axis in
the t0 ego frame), length (``size[1]``), width (``size[0]``; nuScenes sizes are w, l, h).
``gt_future[j]`` is the instance's annotated centre at keyframe ``t0 + (j + 1) * dt / 0.5 s``
in the t0 ego frame; ``gt_future_valid`` is False where that keyframe has no annotation of the
instance (track ended, or the scene did), and an invalid step repeats the last valid position.
``gt_num_points`` is the annotation's ``num_lidar_pts``. Scene occupancy targets are rasterised
from the futures by :class:`~pedpnp.data.datamodule.FrameDataset` on the scene grid (input grid at
``scene_stride`` x its cell: 200 x 200 at 0.4 m at ``scale=paper``).

Map. :data:`MAP_CHANNELS` are binary rasters of the map expansion in the t0 ego frame: polygon
layers filled by a vectorised scanline (winding rule, holes cut out, every cell whose centre lies
inside), line layers (dividers, traffic lights) drawn one cell wide. When the location's map file
is absent, a warning names the missing file and the channels stay zero.

Splits. ``scene_splits`` maps each pedpnp split to a devkit split name or an explicit list of scene
names. The devkit's scene lists (``nuscenes/utils/splits.py``: train 700, val 150, test 150,
mini_train 8, mini_val 2) are reproduced below. For a ``*-mini`` version the names ``train`` /
``val`` mean ``mini_train`` / ``mini_val``. The official test scenes have no annotations, so the
default ``test`` split is ``val`` (``conf/data/nuscenes.yaml``), as the literature reports val.

Cache. ``cache_dir/nuscenes/<key>/<split>/scene_NNNNNN.npz`` (NNNNNN: the number in the scene's
name) in SimTown's format, a manifest per split, atomic writes, resume: the JSON tables are read
once, by the first ``prepare_data`` that finds a scene missing, never during training. The key
hashes the grid, sweeps, horizon, options, version, root, scene lists and the tables' and maps'
sizes and modification times (not their bytes: trainval's tables are gigabytes).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
import shutil
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pedpnp.core.geometry import BEVGrid, wrap_angle
from pedpnp.data.datamodule import _CachedDataModule, _check_split_names, resolve_data_root
from pedpnp.data.simtown.generate import (
    POINT_QUANTUM,
    _dequantise,
    _sha256,
    load_scene,
    save_scene,
    write_json_atomic,
)
from pedpnp.data.types import RawFrame

log = logging.getLogger(__name__)

READER_VERSION = 1
KEYFRAME_DT = 0.5
LIDAR_CHANNEL = "LIDAR_TOP"
PEDESTRIAN_PREFIX = "human.pedestrian."

#: Map raster channels, in order (recorded in every frame's ``meta["map_channels"]``).
MAP_CHANNELS = (
    "drivable_area",
    "road_segment",
    "intersection",  # road_segment with is_intersection
    "road_block",
    "lane",
    "lane_connector",
    "ped_crossing",
    "walkway",
    "stop_line",
    "carpark_area",
    "road_divider",
    "lane_divider",
    "traffic_light",
)
_LINE_LAYERS = ("road_divider", "lane_divider", "traffic_light")

#: The columns of each table this reader uses.
TABLES: dict[str, tuple[str, ...]] = {
    "scene": ("token", "name", "log_token"),
    "log": ("token", "location"),
    "sample": ("token", "timestamp", "scene_token"),
    "sample_data": (
        "token",
        "sample_token",
        "ego_pose_token",
        "calibrated_sensor_token",
        "timestamp",
        "is_key_frame",
        "filename",
        "prev",
    ),
    "ego_pose": ("token", "translation", "rotation"),
    "calibrated_sensor": ("token", "sensor_token", "translation", "rotation"),
    "sensor": ("token", "channel"),
    "sample_annotation": (
        "token",
        "sample_token",
        "instance_token",
        "translation",
        "size",
        "rotation",
        "num_lidar_pts",
    ),
    "instance": ("token", "category_token"),
    "category": ("token", "name"),
}

# The devkit's official scene splits (python-sdk/nuscenes/utils/splits.py), as number ranges.
_DEVKIT_RANGES = {
    "train": (
        "1-2 4-11 19-34 41-76 120-135 138-139 149-152 154-155 157-168 170-185 187-188 190-196 "
        "199-200 202-204 206-214 218-220 222 224-264 283-306 315-318 321 323-324 328 347-386 "
        "388-403 405-408 410-459 461-465 467-469 471-472 474-480 499-502 504-515 517-518 525-539 "
        "541-546 566 568 570-578 580 582-600 639-679 681 683-689 695-698 700-701 703-719 726-728 "
        "730-731 733-741 744 746-747 749-752 757-765 767-769 786-787 789-792 803-806 808-813 "
        "815-817 819-822 847-856 858 860-866 868-873 875-878 880 882-903 945 947 949 952-953 "
        "955-961 975-984 988-992 994-1025 1044-1058 1074-1102 1104-1110"
    ),
    "val": (
        "3 12-18 35-36 38-39 92-110 221 268-278 329-332 344-346 519-524 552-565 625-627 629-630 "
        "632-638 770-771 775 777-778 780-784 794-800 802 904-917 919-931 962-963 966-969 971-972 "
        "1059-1073"
    ),
    "test": (
        "77-91 111-119 140 142-148 265-266 279-282 307-314 333-343 481-498 547-551 601-604 "
        "606-624 827-831 833-842 844-846 932-933 935-943 1026-1043"
    ),
    "mini_train": "61 553 655 757 796 1077 1094 1100",
    "mini_val": "103 916",
}


class NuScenesError(ValueError):
    """Malformed or missing nuScenes input; the message names the file."""


def _expand(ranges: str) -> list[str]:
    out: list[str] = []
    for part in ranges.split():
        lo, _, hi = part.partition("-")
        out.extend(f"scene-{n:04d}" for n in range(int(lo), int(hi or lo) + 1))
    return out


#: ``{devkit split: [scene names]}`` in the devkit's order.
DEVKIT_SPLITS: dict[str, list[str]] = {k: _expand(v) for k, v in _DEVKIT_RANGES.items()}


def split_scene_names(spec: str | Sequence[str], version: str) -> list[str]:
    """Scene names of a split: a devkit split name (``train``/``val`` mean ``mini_train`` /
    ``mini_val`` for a ``*-mini`` version) or an explicit list of names."""
    if not isinstance(spec, str):
        return [str(s) for s in spec]
    name = f"mini_{spec}" if version.endswith("mini") and spec in ("train", "val") else spec
    if name not in DEVKIT_SPLITS:
        raise ValueError(
            f"data.scene_splits: unknown nuScenes split {spec!r}; allowed: "
            f"{', '.join(DEVKIT_SPLITS)} or a list of scene names"
        )
    return list(DEVKIT_SPLITS[name])


# --------------------------------------------------------------------------------------------
# rigid transforms


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` of quaternions ``(..., 4)`` in nuScenes order
    ``[w, x, y, z]`` (normalised first). ``R @ v`` rotates a vector from the local frame into the
    parent frame (sensor -> ego, ego -> global, box -> global)."""
    q = np.asarray(q, np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


@dataclass(frozen=True)
class Rigid:
    """A rigid transform local -> parent: ``p_parent = R @ p_local + t`` (``R (3, 3)``, ``t (3,)``)."""

    R: np.ndarray
    t: np.ndarray

    @staticmethod
    def from_record(record: dict[str, Any]) -> Rigid:
        """From a nuScenes record's ``rotation`` (w, x, y, z) and ``translation`` (metres)."""
        return Rigid(
            quaternion_to_matrix(record["rotation"]), np.asarray(record["translation"], float)
        )

    def inverse(self) -> Rigid:
        """Parent -> local."""
        return Rigid(self.R.T, -self.R.T @ self.t)

    def __matmul__(self, other: Rigid) -> Rigid:
        """``self @ other``: apply ``other`` first."""
        return Rigid(self.R @ other.R, self.R @ other.t + self.t)

    def apply(self, p: np.ndarray) -> np.ndarray:
        """Points ``(..., 3)`` local -> parent."""
        return p @ self.R.T + self.t


def global_to_ego(xyz: np.ndarray, ego: Rigid) -> np.ndarray:
    """Global points ``(..., 3)`` into the ego frame of pose ``ego`` (ego -> global)."""
    return (xyz - ego.t) @ ego.R


def global_xy_to_ego(xy: np.ndarray, ego: Rigid) -> np.ndarray:
    """Global map points ``(..., 2)`` (taken at the ego's height) into the ego frame's ``(x, y)``."""
    z = np.full((*xy.shape[:-1], 1), ego.t[2])
    return global_to_ego(np.concatenate([xy, z], -1), ego)[..., :2]


# --------------------------------------------------------------------------------------------
# files


def read_table(folder: Path, name: str) -> list[dict[str, Any]]:
    """Rows of ``folder/<name>.json``; :class:`NuScenesError` naming the file when it is missing,
    not JSON, not a list of records, or a record lacks a column of :data:`TABLES`."""
    path = Path(folder) / f"{name}.json"
    if not path.is_file():
        raise NuScenesError(f"{path}: nuScenes table missing")
    try:
        rows = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as e:
        raise NuScenesError(f"{path}: cannot read nuScenes table ({e})") from e
    except json.JSONDecodeError as e:
        raise NuScenesError(f"{path}: not valid JSON (line {e.lineno}: {e.msg})") from e
    if not isinstance(rows, list):
        raise NuScenesError(f"{path}: expected a JSON list of records, got {type(rows).__name__}")
    need = set(TABLES.get(name, ("token",)))
    bad = next(
        (i for i, r in enumerate(rows) if not isinstance(r, dict) or not need <= r.keys()), None
    )
    if bad is not None:
        got = sorted(rows[bad]) if isinstance(rows[bad], dict) else type(rows[bad]).__name__
        raise NuScenesError(f"{path}: record {bad} lacks columns of {sorted(need)} (has {got})")
    return rows


def read_lidar(path: Path) -> np.ndarray:
    """``(P, 5)`` float32 ``x, y, z, intensity, ring`` of a ``.pcd.bin`` (sensor frame, metres);
    :class:`NuScenesError` naming the file when it is missing or truncated."""
    path = Path(path)
    try:
        size = path.stat().st_size
    except OSError as e:
        raise NuScenesError(
            f"{path}: LiDAR file missing (is this version's blob extracted?)"
        ) from e
    if size % 20:
        raise NuScenesError(
            f"{path}: truncated LiDAR file: {size} bytes is not a whole number of points "
            "(5 float32 = 20 bytes each)"
        )
    pts = np.fromfile(path, np.float32).reshape(-1, 5)
    if not np.isfinite(pts[:, :3]).all():
        raise NuScenesError(f"{path}: LiDAR file holds NaN or Inf coordinates")
    return pts


# --------------------------------------------------------------------------------------------
# map expansion


def rasterize_polygons(edges: np.ndarray, grid: BEVGrid) -> np.ndarray:
    """Fill polygons given as directed edges ``(E, 4)`` ``x_a, y_a, x_b, y_b`` (metres, the grid's
    frame) into an ``(H, W)`` bool mask: a cell is set when the winding number at its centre is
    non-zero. With exteriors counter-clockwise and holes clockwise this is the union of the
    polygons minus their holes. One vectorised scanline over every (edge, row) crossing.
    """
    h, w = grid.shape
    if edges.shape[0] == 0:
        return np.zeros((h, w), bool)
    xa, ya, xb, yb = edges.T
    lo, hi = np.minimum(ya, yb), np.maximum(ya, yb)
    # rows whose centre y_c satisfies lo <= y_c < hi (half-open: a vertex is counted once)
    r0 = np.clip(np.ceil((lo - grid.y_min) / grid.resolution - 0.5), 0, h).astype(np.int64)
    r1 = np.clip(np.ceil((hi - grid.y_min) / grid.resolution - 0.5), 0, h).astype(np.int64)
    n = np.maximum(r1 - r0, 0)
    e = np.repeat(np.arange(edges.shape[0]), n)
    rows = r0[e] + np.arange(e.size) - np.repeat(np.cumsum(n) - n, n)
    yc = grid.y_min + (rows + 0.5) * grid.resolution
    xc = xa[e] + (yc - ya[e]) * (xb[e] - xa[e]) / (yb[e] - ya[e])
    # the ray from a cell centre to +x crosses the edge when the centre lies left of x_c:
    # upward edges add +1, downward -1, to cells 0 .. ends-1 of the row
    ends = np.clip(np.ceil((xc - grid.x_min) / grid.resolution - 0.5), 0, w).astype(np.int64)
    sign = np.where(yb[e] > ya[e], 1.0, -1.0)
    diff = np.bincount(rows * (w + 1), sign, h * (w + 1))
    diff -= np.bincount(rows * (w + 1) + ends, sign, h * (w + 1))
    winding = np.cumsum(diff.reshape(h, w + 1), 1)[:, :w]
    return np.abs(winding) > 0.5


def rasterize_lines(segments: np.ndarray, grid: BEVGrid) -> np.ndarray:
    """Mark every cell that segments ``(S, 4)`` ``x_a, y_a, x_b, y_b`` (metres, the grid's frame)
    pass through, sampled every half cell: an ``(H, W)`` bool mask."""
    h, w = grid.shape
    out = np.zeros((h, w), bool)
    if segments.shape[0] == 0:
        return out
    a, b = segments[:, :2], segments[:, 2:]
    n = np.ceil(np.linalg.norm(b - a, axis=1) / (0.5 * grid.resolution)).astype(np.int64) + 1
    s = np.repeat(np.arange(segments.shape[0]), n)
    k = np.arange(s.size) - np.repeat(np.cumsum(n) - n, n)
    f = (k / np.maximum(n[s] - 1, 1))[:, None]
    rc = grid.pixel_index(a[s] + f * (b[s] - a[s]))
    ok = (rc[:, 0] >= 0) & (rc[:, 0] < h) & (rc[:, 1] >= 0) & (rc[:, 1] < w)
    out[rc[ok, 0], rc[ok, 1]] = True
    return out


@dataclass
class _PolygonLayer:
    edges: np.ndarray  # (E, 4) global, exteriors CCW, holes CW
    edge_polygon: np.ndarray  # (E,) polygon index
    bbox: np.ndarray  # (K, 4) x_min, y_min, x_max, y_max per polygon


class MapExpansion:
    """The geometry of one ``maps/expansion/<location>.json`` (global metres), per channel of
    :data:`MAP_CHANNELS`, ready to rasterise around any ego pose."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        try:
            obj = json.loads(self.path.read_text())
        except json.JSONDecodeError as e:
            raise NuScenesError(f"{self.path}: not valid JSON (line {e.lineno}: {e.msg})") from e
        except (OSError, UnicodeDecodeError) as e:
            raise NuScenesError(f"{self.path}: cannot read map expansion ({e})") from e
        for key in ("node", "polygon", "line"):
            if not isinstance(obj.get(key), list):
                raise NuScenesError(f"{self.path}: map expansion lacks its {key!r} list")
        try:
            nodes = {n["token"]: (float(n["x"]), float(n["y"])) for n in obj["node"]}
            self._polygons = {p["token"]: p for p in obj["polygon"]}
            lines = {ln["token"]: ln["node_tokens"] for ln in obj["line"]}
            self._nodes = nodes
            self.layers: dict[str, _PolygonLayer | np.ndarray] = {}
            for ch in MAP_CHANNELS:
                if ch in _LINE_LAYERS:
                    self.layers[ch] = self._segments(
                        [lines[r["line_token"]] for r in obj.get(ch, [])]
                    )
                    continue
                if ch == "drivable_area":
                    tokens = [t for r in obj.get(ch, []) for t in r["polygon_tokens"]]
                elif ch == "intersection":
                    seg = obj.get("road_segment", [])
                    tokens = [r["polygon_token"] for r in seg if r.get("is_intersection")]
                else:
                    tokens = [r["polygon_token"] for r in obj.get(ch, [])]
                self.layers[ch] = self._polygon_layer(tokens)
        except (KeyError, TypeError, ValueError) as e:
            raise NuScenesError(
                f"{self.path}: malformed map expansion ({type(e).__name__}: {e})"
            ) from e

    def _xy(self, tokens: Sequence[str]) -> np.ndarray:
        return np.array([self._nodes[t] for t in tokens], np.float64).reshape(-1, 2)

    def _segments(self, node_lists: Iterable[Sequence[str]]) -> np.ndarray:
        segs = [np.concatenate([v[:-1], v[1:]], 1) for v in map(self._xy, node_lists) if len(v) > 1]
        return np.concatenate(segs, 0) if segs else np.zeros((0, 4))

    def _polygon_layer(self, tokens: Sequence[str]) -> _PolygonLayer:
        rings, ring_poly, ring_hole = [], [], []
        for k, tok in enumerate(tokens):
            poly = self._polygons[tok]
            for nodes, hole in [(poly["exterior_node_tokens"], False)] + [
                (h["node_tokens"], True) for h in poly.get("holes", [])
            ]:
                v = self._xy(nodes)
                if len(v) >= 3:
                    rings.append(v)
                    ring_poly.append(k)
                    ring_hole.append(hole)
        if not rings:
            return _PolygonLayer(np.zeros((0, 4)), np.zeros(0, np.int64), np.zeros((0, 4)))
        sizes = np.array([len(r) for r in rings])
        a = np.concatenate(rings, 0)
        ring = np.repeat(np.arange(len(rings)), sizes)
        first = np.repeat(np.cumsum(sizes) - sizes, sizes)
        nxt = np.arange(a.shape[0]) + 1
        nxt[np.cumsum(sizes) - 1] = first[np.cumsum(sizes) - 1]  # close each ring
        b = a[nxt]
        area2 = np.bincount(ring, a[:, 0] * b[:, 1] - b[:, 0] * a[:, 1], len(rings))
        want = np.where(np.array(ring_hole), -1.0, 1.0)
        flip = (np.sign(area2) * want < 0)[ring]
        a2, b2 = np.where(flip[:, None], b, a), np.where(flip[:, None], a, b)
        edge_poly = np.asarray(ring_poly)[ring]
        k = len(tokens)
        bbox = np.stack(
            [
                _reduce(np.minimum, a[:, 0], edge_poly, k, np.inf),
                _reduce(np.minimum, a[:, 1], edge_poly, k, np.inf),
                _reduce(np.maximum, a[:, 0], edge_poly, k, -np.inf),
                _reduce(np.maximum, a[:, 1], edge_poly, k, -np.inf),
            ],
            1,
        )
        return _PolygonLayer(np.concatenate([a2, b2], 1), edge_poly, bbox)

    def rasterize(self, ego: Rigid, grid: BEVGrid) -> np.ndarray:
        """``(M, H, W)`` uint8 map channels over ``grid`` in the ego frame of ``ego`` (ego ->
        global). Only polygons whose bounding box meets the grid's footprint are drawn."""
        corners = np.array(
            [
                [grid.x_min, grid.y_min],
                [grid.x_max, grid.y_min],
                [grid.x_min, grid.y_max],
                [grid.x_max, grid.y_max],
            ]
        )
        foot = ego.apply(np.concatenate([corners, np.zeros((4, 1))], 1))[:, :2]
        lo, hi = foot.min(0) - grid.resolution, foot.max(0) + grid.resolution
        out = np.zeros((len(MAP_CHANNELS), *grid.shape), np.uint8)
        for c, ch in enumerate(MAP_CHANNELS):
            layer = self.layers[ch]
            if isinstance(layer, np.ndarray):
                seg = layer
                keep = (np.minimum(seg[:, 0], seg[:, 2]) <= hi[0]) & (
                    np.maximum(seg[:, 0], seg[:, 2]) >= lo[0]
                )
                keep &= (np.minimum(seg[:, 1], seg[:, 3]) <= hi[1]) & (
                    np.maximum(seg[:, 1], seg[:, 3]) >= lo[1]
                )
                seg = seg[keep]
                ego_seg = np.concatenate(
                    [global_xy_to_ego(seg[:, :2], ego), global_xy_to_ego(seg[:, 2:], ego)], 1
                )
                out[c] = rasterize_lines(ego_seg, grid)
                continue
            meet = (layer.bbox[:, 0] <= hi[0]) & (layer.bbox[:, 2] >= lo[0])
            meet &= (layer.bbox[:, 1] <= hi[1]) & (layer.bbox[:, 3] >= lo[1])
            e = layer.edges[meet[layer.edge_polygon]]
            ego_e = np.concatenate(
                [global_xy_to_ego(e[:, :2], ego), global_xy_to_ego(e[:, 2:], ego)], 1
            )
            out[c] = rasterize_polygons(ego_e, grid)
        return out


def _reduce(fn: np.ufunc, values: np.ndarray, index: np.ndarray, n: int, fill: float) -> np.ndarray:
    out = np.full(n, fill)
    fn.at(out, index, values)
    return out


# --------------------------------------------------------------------------------------------
# the database


class NuScenesDB:
    """The tables of one version, indexed by token. Only ``LIDAR_TOP`` sample_data (and the ego
    poses they use) are kept, which keeps trainval's tables to a fraction of their size in memory.
    """

    def __init__(self, root: str | os.PathLike[str], version: str) -> None:
        self.root = Path(root)
        self.folder = version_folder(self.root, version)
        self.version = version
        t = {name: read_table(self.folder, name) for name in TABLES}
        sensors = {r["token"] for r in t["sensor"] if r["channel"] == LIDAR_CHANNEL}
        self.calib = {r["token"]: r for r in t["calibrated_sensor"] if r["sensor_token"] in sensors}
        self.sample_data = {
            r["token"]: r for r in t["sample_data"] if r["calibrated_sensor_token"] in self.calib
        }
        used = {r["ego_pose_token"] for r in self.sample_data.values()}
        self.ego_pose = {r["token"]: r for r in t["ego_pose"] if r["token"] in used}
        self.keyframe_lidar = {
            r["sample_token"]: r for r in self.sample_data.values() if r["is_key_frame"]
        }
        self.scenes = {r["name"]: r for r in t["scene"]}
        self.logs = {r["token"]: r for r in t["log"]}
        samples: dict[str, list[dict[str, Any]]] = {}
        for r in t["sample"]:
            samples.setdefault(r["scene_token"], []).append(r)
        self.scene_samples = {
            k: sorted(v, key=lambda r: r["timestamp"]) for k, v in samples.items()
        }
        cats = {r["token"]: r["name"] for r in t["category"]}
        inst_cat = {r["token"]: cats.get(r["category_token"], "") for r in t["instance"]}
        self.pedestrians: dict[str, list[dict[str, Any]]] = {}
        for r in t["sample_annotation"]:
            if inst_cat.get(r["instance_token"], "").startswith(PEDESTRIAN_PREFIX):
                self.pedestrians.setdefault(r["sample_token"], []).append(r)

    def get(self, table: str, token: str, referrer: str) -> dict[str, Any]:
        """The row ``token`` of ``table``; :class:`NuScenesError` naming the table file if absent."""
        rows = {
            "sample_data": self.sample_data,
            "ego_pose": self.ego_pose,
            "calibrated_sensor": self.calib,
        }[table]
        if token not in rows:
            raise NuScenesError(
                f"{self.folder / f'{table}.json'}: no {table} {token!r} ({referrer})"
            )
        return rows[token]

    def location(self, scene: dict[str, Any]) -> str:
        """The scene's map location (``log.location``, e.g. ``singapore-onenorth``)."""
        if scene["log_token"] not in self.logs:
            raise NuScenesError(
                f"{self.folder / 'log.json'}: no log {scene['log_token']!r} (scene {scene['name']})"
            )
        return str(self.logs[scene["log_token"]]["location"])

    def ego(self, sd: dict[str, Any]) -> Rigid:
        """Ego -> global at the time of sample_data ``sd``."""
        return Rigid.from_record(
            self.get("ego_pose", sd["ego_pose_token"], f"sample_data {sd['token']}")
        )

    def sensor(self, sd: dict[str, Any]) -> Rigid:
        """Sensor -> ego of sample_data ``sd`` (its calibrated_sensor)."""
        return Rigid.from_record(
            self.get(
                "calibrated_sensor", sd["calibrated_sensor_token"], f"sample_data {sd['token']}"
            )
        )

    def sweep_chain(self, sd: dict[str, Any], num_sweeps: int, stride: int) -> list[dict[str, Any]]:
        """``sd`` and up to ``num_sweeps - 1`` earlier LIDAR_TOP sample_data, ``stride`` apart."""
        chain, cur = [sd], sd
        while len(chain) < num_sweeps:
            for _ in range(stride):
                if not cur["prev"]:
                    return chain
                cur = self.get("sample_data", cur["prev"], f"prev of sample_data {cur['token']}")
            chain.append(cur)
        return chain


def version_folder(root: Path, version: str) -> Path:
    """``root/version``, or :class:`NuScenesError` naming it (and the versions that are there)."""
    root = Path(root)
    if not root.is_dir():
        raise NuScenesError(f"{root}: nuScenes root folder not found (set data.root)")
    folder = root / version
    if not folder.is_dir():
        found = sorted(p.name for p in root.iterdir() if p.is_dir() and p.name.startswith("v1.0"))
        raise NuScenesError(
            f"{folder}: no such nuScenes version folder (data.version={version!r}); "
            f"found: {', '.join(found) or 'none'}"
        )
    return folder


def _quantise(points: np.ndarray) -> np.ndarray:
    """x, y, z snapped to :data:`POINT_QUANTUM` so the cache stores them exactly as int16."""
    out = points.astype(np.float32)
    out[:, :3] = _dequantise(np.round(points[:, :3].astype(np.float64) / POINT_QUANTUM))
    return out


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
    step (``dt / 0.5 s``). Shapes follow :class:`~pedpnp.data.types.RawFrame`."""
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
    # pedestrian tracks over the scene's K keyframes and P instances: (K, P, ...)
    index = {s["token"]: k for k, s in enumerate(samples)}
    anns = [a for s in samples for a in db.pedestrians.get(s["token"], [])]
    inst = sorted({a["instance_token"] for a in anns})
    ii = {t: i for i, t in enumerate(inst)}
    K, P = len(samples), len(inst)
    pos, quat = np.zeros((K, P, 3)), np.tile([1.0, 0, 0, 0], (K, P, 1))
    size, npts, valid = np.zeros((K, P, 3)), np.zeros((K, P), np.int64), np.zeros((K, P), bool)
    if anns:
        k = np.array([index[a["sample_token"]] for a in anns])
        i = np.array([ii[a["instance_token"]] for a in anns])
        pos[k, i] = np.array([a["translation"] for a in anns], float)
        quat[k, i] = np.array([a["rotation"] for a in anns], float)
        size[k, i] = np.array([a["size"] for a in anns], float)
        npts[k, i] = np.array([a["num_lidar_pts"] for a in anns], np.int64)
        valid[k, i] = True
    steps = np.arange(1, num_future + 1) * future_step
    t_first = samples[0]["timestamp"]
    frames = []
    for k in range(0, K, keyframe_stride):
        e0 = db.ego(kf[k])
        # LiDAR: each sweep sensor -> ego(t_s) -> global -> ego(t0), one matrix per sweep
        parts = []
        for s, sd in enumerate(db.sweep_chain(kf[k], num_sweeps, sweep_stride)):
            raw = read_lidar(db.root / sd["filename"])
            raw = raw[np.hypot(raw[:, 0], raw[:, 1]) >= min_point_range]
            to_e0 = e0.inverse() @ db.ego(sd) @ db.sensor(sd)
            xyz = to_e0.apply(raw[:, :3].astype(np.float64))
            xyz = xyz[grid.contains(xyz[:, :2])]
            parts.append(np.concatenate([xyz, np.full((len(xyz), 1), float(s))], 1))
        points = _quantise(np.concatenate(parts, 0))
        points = points[grid.contains(points[:, :2])]
        # labels at t0
        cand = np.flatnonzero(valid[k])
        c0 = global_to_ego(pos[k, cand], e0)
        lab = cand[grid.contains(c0[:, :2])]
        c0 = global_to_ego(pos[k, lab], e0)
        forward = quaternion_to_matrix(quat[k, lab])[..., 0] @ e0.R  # box x axis in the ego frame
        heading = np.arctan2(forward[:, 1], forward[:, 0])
        boxes = np.stack(
            [c0[:, 0], c0[:, 1], wrap_angle(heading), size[k, lab, 1], size[k, lab, 0]], -1
        )
        # futures: the annotation at keyframe k + step, else the last valid position
        fk = k + steps
        inb = fk < K
        fkc = np.minimum(fk, K - 1)
        fv = valid[fkc][:, lab] & inb[:, None]  # (T, N)
        track = np.concatenate([pos[k, lab][None], pos[fkc][:, lab]], 0)  # (T + 1, N, 3)
        last = np.maximum.accumulate(np.where(fv, np.arange(1, num_future + 1)[:, None], 0), 0)
        filled = np.take_along_axis(track, last[..., None], 0)  # (T, N, 3)
        fut = global_to_ego(filled, e0)[..., :2].transpose(1, 0, 2)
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
            gt_num_points=npts[k, lab].astype(np.int32),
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
    return frames


def scene_number(name: str, fallback: int) -> int:
    """``scene-0061`` -> 61 (the cache file's number); ``fallback`` for other names."""
    m = re.fullmatch(r"scene-(\d+)", name)
    return int(m.group(1)) if m else fallback


# --------------------------------------------------------------------------------------------
# the DataModule


class NuScenesDataModule(_CachedDataModule):
    """nuScenes keyframes as :class:`~pedpnp.data.types.Frame` s (see the module docstring).

    ``root`` (required) holds ``<version>/``, ``samples/``, ``sweeps/`` and ``maps/``.
    ``scene_splits = {split: devkit split name | [scene names]}``; ``splits`` (``{split: [first,
    count]}``, the key the ``scale`` presets set) keeps the first ``count`` scenes of a split
    (``first`` is ignored; count < 0 = all). ``sim`` holds :class:`~pedpnp.data.simtown.SimConfig`
    fields of which only the grid (``x_min .. resolution``), ``num_sweeps``, ``horizon`` and ``dt``
    are used; ``dt`` must be a multiple of the 0.5 s keyframe step. ``keyframe_stride`` keyframes
    between frames, ``sweep_stride`` LiDAR sweeps (20 Hz) between stacked sweeps,
    ``min_point_range`` metres around the sensor dropped. ``generate_workers`` is accepted for the
    shared presets; preparation runs in this process (the tables are loaded once).
    """

    def __init__(
        self,
        sim: dict[str, Any],
        voxel: dict[str, float],
        root: str | None = None,
        version: str = "v1.0-mini",
        scene_splits: dict[str, Any] | None = None,
        splits: dict[str, Sequence[int]] | None = None,
        keyframe_stride: int = 1,
        sweep_stride: int = 1,
        min_point_range: float = 1.0,
        cache_dir: str = ".cache",
        scene_stride: int = 4,
        occupancy_radius: float = 0.3,
        batch_size: int = 2,
        num_workers: int = 0,
        generate_workers: int = 1,
    ) -> None:
        if not root:
            raise ValueError(
                "data.root is not set: point it at your nuScenes copy (the folder holding "
                "v1.0-mini/ or v1.0-trainval/, samples/, sweeps/, maps/), e.g. "
                "data.root=/data/nuscenes, or set PEDPNP_NUSCENES_ROOT"
            )
        super().__init__(
            sim, voxel, scene_stride, occupancy_radius, batch_size, num_workers, generate_workers
        )
        c = self.sim_cfg
        for axis in ("height", "width"):
            if getattr(self.input_grid, axis) % 8:
                raise ValueError(
                    f"data.sim: the input grid's {axis} ({getattr(self.input_grid, axis)} cells) "
                    "must be a multiple of 8 (the backbone down-samples by 8)"
                )
        ratio = c.dt / KEYFRAME_DT
        if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
            raise ValueError(f"data.sim.dt = {c.dt}: must be a multiple of the 0.5 s keyframe step")
        for name, v in (("keyframe_stride", keyframe_stride), ("sweep_stride", sweep_stride)):
            if int(v) != v or v < 1:
                raise ValueError(f"data.{name} = {v!r}: must be a positive integer")
        if min_point_range < 0:
            raise ValueError(f"data.min_point_range = {min_point_range!r}: must be >= 0")
        self.future_step = round(ratio)
        self.keyframe_stride, self.sweep_stride = int(keyframe_stride), int(sweep_stride)
        self.min_point_range = float(min_point_range)
        self.data_root = resolve_data_root(root)
        self.version = str(version)
        folder = version_folder(self.data_root, self.version)
        for name in TABLES:
            if not (folder / f"{name}.json").is_file():
                raise NuScenesError(f"{folder / f'{name}.json'}: nuScenes table missing")
        spec = dict(scene_splits or {"train": "train", "val": "val", "test": "val"})
        _check_split_names(list(spec), "scene_splits")
        limits = dict(splits or {})
        _check_split_names(list(limits), "splits")
        rows = read_table(folder, "scene")
        present = {r["name"]: j for j, r in enumerate(rows)}
        numbers = {n: scene_number(n, j) for n, j in present.items()}
        if len(set(numbers.values())) < len(numbers):
            numbers = dict(present)  # names without unique numbers: the scene table's row
        self.numbers = numbers
        self.splits = {}
        for split, s in spec.items():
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

    @property
    def map_channels(self) -> int:
        return len(MAP_CHANNELS)

    def _cache_key(self, folder: Path) -> str:
        def stat(p: Path) -> list[Any]:
            st = p.stat()
            return [p.name, st.st_size, st.st_mtime_ns]

        maps = sorted((self.data_root / "maps" / "expansion").glob("*.json"))
        c = self.sim_cfg
        blob = {
            "reader": READER_VERSION,
            "grid": [c.x_min, c.x_max, c.y_min, c.y_max, c.resolution],
            "num_sweeps": c.num_sweeps,
            "horizon": c.horizon,
            "dt": c.dt,
            "options": [self.keyframe_stride, self.sweep_stride, self.min_point_range],
            "root": str(self.data_root.resolve()),
            "version": self.version,
            "splits": self.splits,
            "tables": [stat(folder / f"{n}.json") for n in sorted(TABLES)],
            "maps": [stat(p) for p in maps],
        }
        return hashlib.sha256(json.dumps(blob, sort_keys=True).encode()).hexdigest()[:12]

    def scene_file(self, split: str, name: str) -> Path:
        return self.root / split / f"scene_{self.numbers[name]:06d}.npz"

    def scene_files(self, split: str) -> list[Path]:
        return [self.scene_file(split, n) for n in self.splits[split]]

    def database(self) -> NuScenesDB:
        """The tables, read on first use."""
        if self._db is None:
            log.info("reading nuScenes %s tables from %s", self.version, self.data_root)
            self._db = NuScenesDB(self.data_root, self.version)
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
        c = self.sim_cfg
        return scene_frames(
            db,
            name,
            self.input_grid,
            num_sweeps=c.num_sweeps,
            num_future=self.num_steps,
            future_step=self.future_step,
            keyframe_stride=self.keyframe_stride,
            sweep_stride=self.sweep_stride,
            min_point_range=self.min_point_range,
            map_expansion=self.map_expansion(db.location(db.scenes[name])),
            scene_id=self.numbers[name],
        )

    def prepare_data(self, progress: bool = True) -> None:
        """Write the missing scene files of every split and its manifest (resumes)."""
        from tqdm import tqdm

        for split, names in self.splits.items():
            folder = self.root / split
            manifest = folder / "manifest.json"
            wanted = {self.scene_file(split, n).name for n in names}
            if manifest.is_file():
                try:
                    done = set(json.loads(manifest.read_text()).get("files", {}))
                except (json.JSONDecodeError, OSError):
                    done = set()
                if done == wanted and all((folder / f).is_file() for f in wanted):
                    continue
            folder.mkdir(parents=True, exist_ok=True)
            files, frames_n, peds = {}, 0, 0
            for name in tqdm(names, desc=f"nuscenes {split}", disable=not progress):
                out = self.scene_file(split, name)
                if not out.is_file():
                    twins = [self.scene_file(o, name) for o in self.splits if o != split]
                    twin = next((t for t in twins if t.is_file()), None)
                    if twin is not None:  # the same scene in another split (test = val)
                        tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
                        shutil.copyfile(twin, tmp)
                        os.replace(tmp, out)
                    else:
                        save_scene(self.build_scene(name), out)
                fr = load_scene(out)
                frames_n += len(fr)
                peds += sum(len(f.gt_boxes) for f in fr)
                files[out.name] = _sha256(out)
            write_json_atomic(
                manifest,
                {
                    "dataset": "nuscenes",
                    "reader_version": READER_VERSION,
                    "root": str(self.data_root),
                    "version": self.version,
                    "split": split,
                    "scenes": names,
                    "scene_count": len(names),
                    "frame_count": frames_n,
                    "pedestrian_count": peds,
                    "map_channels": list(MAP_CHANNELS),
                    "grid": [
                        self.input_grid.x_min,
                        self.input_grid.x_max,
                        self.input_grid.y_min,
                        self.input_grid.y_max,
                        self.input_grid.resolution,
                    ],
                    "num_sweeps": self.sim_cfg.num_sweeps,
                    "horizon": self.sim_cfg.horizon,
                    "dt": self.sim_cfg.dt,
                    "files": files,
                },
            )
