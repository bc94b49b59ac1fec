"""A tiny nuScenes-format database on disk (tables, ``.pcd.bin`` sweeps, a map expansion) for tests.

Everything is written from the literals below so tests can state their expectations by hand:

* version ``v1.0-mini``; scenes ``scene-0061`` and ``scene-0553`` (devkit ``mini_train``) and
  ``scene-0103`` (``mini_val``); 4 keyframes each, 0.5 s apart, and 2 LIDAR_TOP sweeps 50 ms apart
  before every keyframe; a CAM_FRONT sample_data per keyframe (whose file does not exist: the
  reader must ignore cameras).
* LIDAR_TOP calibration: translation (1.0, 0.0, 1.8), yaw -90 deg (sensor x = ego -y).
* scene-0061 ego: keyframe k at global (100, 200 + k), yaw 90 deg + 0.1 k rad; the sweep 50 ms before
  keyframe k at (100, 200 + k - 0.4), 100 ms before at (100, 200 + k - 0.8), same yaw.
* every LiDAR file: the marker point (2.1, 5.1, -0.9) and a near point (0.3, 0.2, -0.5) in the
  sensor frame, plus 40 ground points (z = -1.75).
* scene-0061 pedestrians: A (adult) at global (97.7, 204.1 + k, 0.9), yaw 180 deg, keyframes 0-3,
  num_lidar_pts 17, 15, 12, 10; B (child) at (103.0, 195.0) then (103.5, 195.0), keyframes 0-1
  only, 0 points; D (adult) at (100, 230), outside a 25.6 m grid; a car at (101, 210).
* scene-0553: ego at (300, 400), yaw 0, no pedestrian (a car only).
* scene-0103: ego at (500, 600), yaw 0; pedestrian E at (503, 601) at every keyframe; its log is
  in ``boston-seaport``, whose map expansion is absent.
* map ``singapore-onenorth``: walkway x 96..98, y 206..208; drivable area x 80..120, y 180..240
  (written clockwise) with a hole x 104..108, y 196..204 (written counter-clockwise); an
  intersection road segment x 99.1..100.9, y 199.1..200.9; a lane divider from (90.2, 200.2) to (90.2, 209.8);
  small lane, ped_crossing, stop_line, carpark, road_block, lane_connector polygons and road
  divider / traffic light lines.

``quirks`` reproduces what a real but truncated nuScenes-format database (a Lyft Level-5 copy) does:

* ``dangling_prev``: the sweeps 50 ms before scene-0061's keyframes 2 and 3
  (``scene-0061_s2_lidar_4``, ``scene-0061_s3_lidar_4``) are not in sample_data.json, but the
  keyframes' ``prev`` still names them;
* ``missing_blob``: ``sweeps/LIDAR_TOP/scene-0061_s1_lidar_4.pcd.bin`` is not written;
* ``lyft_categories``: Lyft's category names ``pedestrian`` and ``car`` instead of nuScenes';
* ``no_lidar_pts``: ``num_lidar_pts`` is -1 everywhere, and absent in scene-0103, which also has a
  pedestrian M at global (506.1, 597.9, 1.0) (size 0.6, 0.6, 1.0; yaw 0) around the marker point
  of every sweep (global (506.1, 597.9, 0.9)) and E raised to z = 1.0 (off the ground points);
* ``no_map``: no ``maps/expansion`` folder (as ``with_map=False``).

:data:`LYFT_QUIRKS` is all of them but the missing blob.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

VERSION = "v1.0-mini"
T0 = 1_533_000_000_000_000  # microseconds
SENSOR_T = [1.0, 0.0, 1.8]
MARKER = (2.1, 5.1, -0.9)
NEAR = (0.3, 0.2, -0.5)
QUIRKS = ("dangling_prev", "missing_blob", "lyft_categories", "no_lidar_pts", "no_map")
LYFT_QUIRKS = ("dangling_prev", "lyft_categories", "no_lidar_pts", "no_map")
#: sample_data records left out by the ``dangling_prev`` quirk
DANGLING = ("scene-0061_s2_lidar_4", "scene-0061_s3_lidar_4")
MISSING_BLOB = "sweeps/LIDAR_TOP/scene-0061_s1_lidar_4.pcd.bin"
LYFT_NAMES = {
    "human.pedestrian.adult": "pedestrian",
    "human.pedestrian.child": "pedestrian",
    "vehicle.car": "car",
}


def yaw_quat(yaw: float) -> list[float]:
    """``[w, x, y, z]`` of a rotation by ``yaw`` about +z."""
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def _scenes(no_lidar_pts: bool = False) -> list[dict]:
    def ego61(k: int, back: float = 0.0) -> tuple[list[float], float]:
        return [100.0, 200.0 + k - back, 0.0], math.pi / 2 + 0.1 * k

    a = [([97.7, 204.1 + k, 0.9], math.pi, n) for k, n in enumerate((17, 15, 12, 10))]
    b = [([103.0, 195.0, 0.8], 0.0, 0), ([103.5, 195.0, 0.8], 0.0, 0)]
    e_z = 1.0 if no_lidar_pts else 0.9
    extra = (
        {
            "ped_m": (
                "human.pedestrian.adult",
                [([506.1, 597.9, 1.0], 0.0, -1)] * 4,
                [0.6, 0.6, 1.0],
            )
        }
        if no_lidar_pts
        else {}
    )
    return [
        {
            "name": "scene-0061",
            "location": "singapore-onenorth",
            "ego": ego61,
            "agents": {
                "ped_a": ("human.pedestrian.adult", a, [0.6, 0.8, 1.75]),
                "ped_b": ("human.pedestrian.child", b, [0.5, 0.5, 1.2]),
                "ped_d": (
                    "human.pedestrian.adult",
                    [([100.0, 230.0, 0.9], 0.0, 5)] * 4,
                    [0.6, 0.7, 1.7],
                ),
                "car_c": ("vehicle.car", [([101.0, 210.0, 0.8], 0.0, 99)] * 4, [1.9, 4.5, 1.6]),
            },
        },
        {
            "name": "scene-0553",
            "location": "singapore-onenorth",
            "ego": lambda k, back=0.0: ([300.0 + k - back, 400.0, 0.0], 0.0),
            "agents": {
                "car_f": ("vehicle.car", [([305.0, 401.0, 0.8], 0.0, 50)] * 4, [1.9, 4.5, 1.6])
            },
        },
        {
            "name": "scene-0103",
            "location": "boston-seaport",
            "ego": lambda k, back=0.0: ([500.0, 600.0, 0.0], 0.0),
            "agents": {
                "ped_e": (
                    "human.pedestrian.adult",
                    [([503.0, 601.0, e_z], 0.0, 8)] * 4,
                    [0.6, 0.7, 1.7],
                ),
                **extra,
            },
        },
    ]


def _points(rng: np.random.Generator) -> np.ndarray:
    ang = rng.uniform(-np.pi, np.pi, 40)
    rad = rng.uniform(3.0, 11.0, 40)
    ground = np.stack([rad * np.cos(ang), rad * np.sin(ang), np.full(40, -1.75)], 1)
    xyz = np.concatenate([[MARKER, NEAR], ground], 0)
    ring = np.arange(len(xyz)) % 32
    return np.concatenate([xyz, rng.uniform(0, 255, (len(xyz), 1)), ring[:, None]], 1).astype(
        np.float32
    )


def _map() -> dict:
    nodes, polygons, lines = [], [], []

    def ring(xy: list[tuple[float, float]]) -> list[str]:
        toks = []
        for x, y in xy:
            toks.append(f"n{len(nodes)}")
            nodes.append({"token": toks[-1], "x": x, "y": y})
        return toks

    def rect(
        x0: float, x1: float, y0: float, y1: float, cw: bool = False
    ) -> list[tuple[float, float]]:
        pts = [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]
        return pts[::-1] if cw else pts

    def polygon(xy: list[tuple[float, float]], holes: list[list[tuple[float, float]]] = ()) -> str:
        tok = f"p{len(polygons)}"
        polygons.append(
            {
                "token": tok,
                "exterior_node_tokens": ring(xy),
                "holes": [{"node_tokens": ring(h)} for h in holes],
            }
        )
        return tok

    def line(xy: list[tuple[float, float]]) -> str:
        tok = f"l{len(lines)}"
        lines.append({"token": tok, "node_tokens": ring(xy)})
        return tok

    da = polygon(rect(80, 120, 180, 240, cw=True), [rect(104, 108, 196, 204)])
    return {
        "version": "1.3",
        "canvas_edge": [2000.0, 2000.0],
        "node": nodes,
        "polygon": polygons,
        "line": lines,
        "drivable_area": [{"token": "da0", "polygon_tokens": [da]}],
        "road_segment": [
            {
                "token": "rs0",
                "polygon_token": polygon(rect(99.1, 100.9, 199.1, 200.9)),
                "is_intersection": True,
            },
            {
                "token": "rs1",
                "polygon_token": polygon(rect(110, 115, 210, 215)),
                "is_intersection": False,
            },
        ],
        "road_block": [{"token": "rb0", "polygon_token": polygon(rect(110, 112, 190, 192))}],
        "lane": [{"token": "ln0", "polygon_token": polygon(rect(101, 103, 200, 210))}],
        "lane_connector": [{"token": "lc0", "polygon_token": polygon(rect(101, 103, 210, 212))}],
        "ped_crossing": [{"token": "pc0", "polygon_token": polygon(rect(95, 105, 211, 212))}],
        "walkway": [{"token": "ww0", "polygon_token": polygon(rect(96, 98, 206, 208))}],
        "stop_line": [{"token": "sl0", "polygon_token": polygon(rect(101, 103, 209, 209.5))}],
        "carpark_area": [{"token": "cp0", "polygon_token": polygon(rect(90, 94, 190, 194))}],
        "road_divider": [{"token": "rd0", "line_token": line([(100.5, 190.0), (100.5, 195.0)])}],
        "lane_divider": [{"token": "ld0", "line_token": line([(90.2, 200.2), (90.2, 209.8)])}],
        "traffic_light": [{"token": "tl0", "line_token": line([(98.0, 203.0), (98.5, 203.0)])}],
        "arcline_path_3": {},
        "connectivity": {},
    }


def write_tiny_nuscenes(
    root: str | Path,
    version: str = VERSION,
    with_map: bool = True,
    quirks: tuple[str, ...] | list[str] = (),
) -> Path:
    """Write the database described in the module docstring under ``root`` (with the named
    ``quirks`` of :data:`QUIRKS`); returns ``root``."""
    unknown = set(quirks) - set(QUIRKS)
    if unknown:
        raise ValueError(f"unknown fixture quirks {sorted(unknown)}; known: {QUIRKS}")
    with_map = with_map and "no_map" not in quirks
    no_pts = "no_lidar_pts" in quirks
    cat_name = (lambda c: LYFT_NAMES[c]) if "lyft_categories" in quirks else (lambda c: c)
    root = Path(root)
    folder = root / version
    for sub in (folder, root / "samples" / "LIDAR_TOP", root / "sweeps" / "LIDAR_TOP"):
        sub.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    t: dict[str, list[dict]] = {
        k: []
        for k in (
            "scene", "log", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor",
            "sample_annotation", "instance", "category", "map", "attribute", "visibility",
        )
    }  # fmt: skip
    t["sensor"] = [
        {"token": "sensor_lidar", "channel": "LIDAR_TOP", "modality": "lidar"},
        {"token": "sensor_cam", "channel": "CAM_FRONT", "modality": "camera"},
    ]
    t["calibrated_sensor"] = [
        {"token": "cs_lidar", "sensor_token": "sensor_lidar", "translation": SENSOR_T,
         "rotation": yaw_quat(-math.pi / 2), "camera_intrinsic": []},
        {"token": "cs_cam", "sensor_token": "sensor_cam", "translation": [1.5, 0.0, 1.5],
         "rotation": yaw_quat(0.0), "camera_intrinsic": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]},
    ]  # fmt: skip
    cats = dict.fromkeys(
        cat_name(c) for c in ("human.pedestrian.adult", "human.pedestrian.child", "vehicle.car")
    )
    t["category"] = [{"token": f"cat_{c}", "name": c, "description": ""} for c in cats]
    for si, sc in enumerate(_scenes(no_pts)):
        name = sc["name"]
        t["log"].append(
            {"token": f"log{si}", "logfile": f"log{si}", "vehicle": "n015",
             "date_captured": "2018-07-24", "location": sc["location"]}
        )  # fmt: skip
        samples = [f"{name}_s{k}" for k in range(4)]
        t["scene"].append(
            {"token": f"{name}_tok", "name": name, "description": "", "log_token": f"log{si}",
             "nbr_samples": 4, "first_sample_token": samples[0], "last_sample_token": samples[-1]}
        )  # fmt: skip
        lidar_chain = []
        for k, s in enumerate(samples):
            ts = T0 + si * 100_000_000 + k * 500_000
            t["sample"].append(
                {"token": s, "timestamp": ts, "scene_token": f"{name}_tok",
                 "prev": samples[k - 1] if k else "", "next": samples[k + 1] if k < 3 else ""}
            )  # fmt: skip
            for back, key in ((0.8, False), (0.4, False), (0.0, True)):
                sd = f"{s}_lidar_{int(back * 10)}"
                pos, yaw = sc["ego"](k, back)
                t["ego_pose"].append(
                    {"token": f"ep_{sd}", "translation": pos, "rotation": yaw_quat(yaw),
                     "timestamp": ts - int(back * 125_000)}
                )  # fmt: skip
                sub = "samples" if key else "sweeps"
                fname = f"{sub}/LIDAR_TOP/{sd}.pcd.bin"
                pts = _points(rng)
                if not ("missing_blob" in quirks and fname == MISSING_BLOB):
                    pts.tofile(root / fname)
                lidar_chain.append(
                    {"token": sd, "sample_token": s, "ego_pose_token": f"ep_{sd}",
                     "calibrated_sensor_token": "cs_lidar", "timestamp": ts - int(back * 125_000),
                     "fileformat": "pcd", "is_key_frame": key, "height": 0, "width": 0,
                     "filename": fname}
                )  # fmt: skip
            t["sample_data"].append(
                {"token": f"{s}_cam", "sample_token": s, "ego_pose_token": f"ep_{s}_lidar_0",
                 "calibrated_sensor_token": "cs_cam", "timestamp": ts, "fileformat": "jpg",
                 "is_key_frame": True, "height": 900, "width": 1600,
                 "filename": f"samples/CAM_FRONT/{s}.jpg", "prev": "", "next": ""}
            )  # fmt: skip
        for j, sd in enumerate(lidar_chain):
            sd["prev"] = lidar_chain[j - 1]["token"] if j else ""
            sd["next"] = lidar_chain[j + 1]["token"] if j + 1 < len(lidar_chain) else ""
        if "dangling_prev" in quirks:
            lidar_chain = [sd for sd in lidar_chain if sd["token"] not in DANGLING]
        t["sample_data"].extend(lidar_chain)
        for agent, (cat, track, size) in sc["agents"].items():
            inst = f"{name}_{agent}"
            toks = [f"{inst}_a{k}" for k in range(len(track))]
            t["instance"].append(
                {"token": inst, "category_token": f"cat_{cat_name(cat)}",
                 "nbr_annotations": len(track),
                 "first_annotation_token": toks[0], "last_annotation_token": toks[-1]}
            )  # fmt: skip
            for k, (xyz, yaw, npts) in enumerate(track):
                ann = {"token": toks[k], "sample_token": samples[k], "instance_token": inst,
                       "visibility_token": "4", "attribute_tokens": [], "translation": xyz,
                       "size": size, "rotation": yaw_quat(yaw), "prev": toks[k - 1] if k else "",
                       "next": toks[k + 1] if k + 1 < len(track) else "",
                       "num_lidar_pts": -1 if no_pts else npts, "num_radar_pts": 0}  # fmt: skip
                if no_pts and name == "scene-0103":
                    del ann["num_lidar_pts"]
                t["sample_annotation"].append(ann)
    t["map"] = [
        {"token": "map0", "log_tokens": ["log0", "log1"], "category": "semantic_prior",
         "filename": "maps/none.png"}
    ]  # fmt: skip
    for name, rows in t.items():
        (folder / f"{name}.json").write_text(json.dumps(rows, indent=0))
    if with_map:
        (root / "maps" / "expansion").mkdir(parents=True, exist_ok=True)
        (root / "maps" / "expansion" / "singapore-onenorth.json").write_text(json.dumps(_map()))
    return root
