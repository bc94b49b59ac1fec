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
float32 point file and map-expansion polygons, so this module reads them directly and needs no
extra dependency. The devkit serves as the tests' oracle only (installed without its
requirements): ``tests/unit/data/nuscenes/test_devkit.py`` reads a SimTown export
(:mod:`pedpnp.data.nuscenes.export`) with both and compares them.

Real-world tables (e.g. a Lyft Level-5 database in nuScenes format, or a truncated copy). Which
categories are pedestrians is :data:`PEDESTRIAN_CATEGORIES` unless ``data.pedestrian_categories``
(glob patterns; a Lyft database: ``[pedestrian]``) says otherwise; a pattern that matches no
category of ``category.json`` is named in one warning. A ``sample_annotation`` without
``num_lidar_pts`` (or with -1) is counted from the t0 sweep (:func:`points_in_box`). A sweep chain
whose ``prev`` names a sample_data that is not in ``sample_data.json`` ends there (see
:meth:`NuScenesDB.sweep_chain`). Every other problem is a :class:`NuScenesError` (a
:class:`~pedpnp.data.cache.DataFileError`) naming the file and the record.

Splits. ``scene_splits`` maps each pedpnp split to a devkit split name or an explicit list of scene
names. The devkit's scene lists (``nuscenes/utils/splits.py``: train 700, val 150, test 150,
mini_train 8, mini_val 2) are reproduced below. For a ``*-mini`` version the names ``train`` /
``val`` mean ``mini_train`` / ``mini_val``. The official test scenes have no annotations, so the
default ``test`` split is ``val`` (``conf/data/nuscenes.yaml``), as the literature reports val.
"""

from __future__ import annotations

import fnmatch
import json
import logging
import os
import re
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pedpnp.core.geometry import Rigid
from pedpnp.data.cache import DataFileError

log = logging.getLogger(__name__)

KEYFRAME_DT = 0.5
LIDAR_CHANNEL = "LIDAR_TOP"
#: Default ``data.pedestrian_categories``: glob patterns over ``category.name``.
PEDESTRIAN_CATEGORIES: tuple[str, ...] = ("human.pedestrian.*",)
#: ``num_lidar_pts`` of an annotation that has none (Lyft writes -1): counted by the reader.
UNKNOWN_POINTS = -1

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
    ),  # num_lidar_pts is optional (UNKNOWN_POINTS when absent)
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


class NuScenesError(DataFileError):
    """Malformed or missing nuScenes input; the message names the file and the record (token)."""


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


def read_table(folder: Path, name: str) -> list[dict[str, Any]]:
    """Rows of ``folder/<name>.json``; :class:`NuScenesError` naming the file when it is missing,
    not JSON, not a list of records, a record lacks a column of :data:`TABLES`, or a token stands
    in two records (the second would silently replace the first: a pedestrian moved, a frame
    doubled)."""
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
        row = rows[bad]
        got = sorted(row) if isinstance(row, dict) else type(row).__name__
        tok = f"token {row['token']!r}; " if isinstance(row, dict) and "token" in row else ""
        raise NuScenesError(
            f"{path}: record {bad} lacks columns of {sorted(need)} ({tok}has {got})"
        )
    first: dict[Any, int] = {}
    for i, r in enumerate(rows):
        token = r.get("token")
        if token is None:
            continue
        if token in first:
            raise NuScenesError(
                f"{path}: duplicate token {token!r} (records {first[token]} and {i}); a nuScenes "
                "table holds each token once"
            )
        first[token] = i
    return rows


def read_lidar(path: Path, record: str = "") -> np.ndarray:
    """``(P, 5)`` float32 ``x, y, z, intensity, ring`` of a ``.pcd.bin`` (sensor frame, metres);
    :class:`NuScenesError` naming the file (and ``record``, e.g. ``sample_data <token>``) when it
    is missing or truncated."""
    path = Path(path)
    of = f" ({record})" if record else ""
    try:
        size = path.stat().st_size
    except OSError as e:
        raise NuScenesError(
            f"{path}: LiDAR file missing{of} (is this version's blob extracted?)"
        ) from e
    if size == 0:
        raise NuScenesError(f"{path}: empty LiDAR file (0 bytes){of}; a sweep has points")
    if size % 20:
        raise NuScenesError(
            f"{path}: truncated LiDAR file: {size} bytes is not a whole number of points "
            f"(5 float32 = 20 bytes each){of}"
        )
    pts = np.fromfile(path, np.float32).reshape(-1, 5)
    if not np.isfinite(pts[:, :3]).all():
        raise NuScenesError(f"{path}: LiDAR file holds NaN or Inf coordinates{of}")
    return pts


def points_in_box(xyz: np.ndarray, box: dict[str, Any]) -> int:
    """How many points ``(P, 3)`` (global frame) lie in an annotation's 3D box (``translation``,
    ``rotation``, ``size`` = w, l, h; faces included): the devkit's ``points_in_box`` rule, the
    definition of ``num_lidar_pts``."""
    local = _rigid(box).apply_inverse(np.asarray(xyz, np.float64))
    w, length, h = (float(v) for v in box["size"])
    half = np.array([length, w, h]) / 2
    return int(np.all(np.abs(local) <= half, axis=1).sum())


def category_matcher(patterns: Sequence[str]) -> Callable[[str], bool]:
    """``name -> bool``: does a category name match any of the glob ``patterns``."""
    pats = tuple(str(p) for p in patterns)
    return lambda name: any(fnmatch.fnmatchcase(name, p) for p in pats)


def _rigid(record: dict[str, Any]) -> Rigid:
    """Local -> parent of a record's ``rotation`` (w, x, y, z) and ``translation`` (metres)."""
    return Rigid.from_quaternion(record["rotation"], record["translation"])


class NuScenesDB:
    """The tables of one version, indexed by token. Only ``LIDAR_TOP`` sample_data (and the ego
    poses they use) are kept, which keeps trainval's tables to a fraction of their size in memory.
    """

    def __init__(
        self,
        root: str | os.PathLike[str],
        version: str,
        pedestrian_categories: Sequence[str] = PEDESTRIAN_CATEGORIES,
    ) -> None:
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
        cats = {r["token"]: str(r["name"]) for r in t["category"]}
        self.pedestrian_categories = tuple(str(p) for p in pedestrian_categories)
        unmatched = [
            p
            for p in self.pedestrian_categories
            if not any(fnmatch.fnmatchcase(n, p) for n in cats.values())
        ]
        if unmatched:
            log.warning(
                "%s: data.pedestrian_categories %s match no category (categories: %s)",
                self.folder / "category.json",
                ", ".join(repr(p) for p in unmatched),
                ", ".join(sorted(set(cats.values()))) or "none",
            )
        is_ped = category_matcher(self.pedestrian_categories)
        ped_cats = {tok for tok, name in cats.items() if is_ped(name)}
        ped_inst = {r["token"] for r in t["instance"] if r["category_token"] in ped_cats}
        self.pedestrians: dict[str, list[dict[str, Any]]] = {}
        for r in t["sample_annotation"]:
            if r["instance_token"] in ped_inst:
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
        return _rigid(self.get("ego_pose", sd["ego_pose_token"], f"sample_data {sd['token']}"))

    def sensor(self, sd: dict[str, Any]) -> Rigid:
        """Sensor -> ego of sample_data ``sd`` (its calibrated_sensor)."""
        return _rigid(
            self.get(
                "calibrated_sensor", sd["calibrated_sensor_token"], f"sample_data {sd['token']}"
            )
        )

    def sweep_chain(
        self,
        sd: dict[str, Any],
        num_sweeps: int,
        stride: int,
        dangling: list[tuple[str, str]] | None = None,
    ) -> list[dict[str, Any]]:
        """``sd`` and up to ``num_sweeps - 1`` earlier LIDAR_TOP sample_data, ``stride`` apart.

        A ``prev`` naming a sample_data that is not in the table (a truncated database) ends the
        chain like a scene's start does; ``(token, missing prev)`` is appended to ``dangling``."""
        chain, cur = [sd], sd
        while len(chain) < num_sweeps:
            for _ in range(stride):
                prev = cur["prev"]
                if not prev:
                    return chain
                if prev not in self.sample_data:
                    if dangling is not None:
                        dangling.append((str(cur["token"]), str(prev)))
                    return chain
                cur = self.sample_data[prev]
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


def scene_number(name: str, fallback: int) -> int:
    """``scene-0061`` -> 61 (the cache file's number); ``fallback`` for other names."""
    m = re.fullmatch(r"scene-(\d+)", name)
    return int(m.group(1)) if m else fallback
