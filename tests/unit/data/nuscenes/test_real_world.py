"""nuScenes reader on real-world tables: the quirks of a truncated nuScenes-format database (a Lyft
Level-5 copy), reproduced by ``write_tiny_nuscenes(quirks=...)`` (see its docstring).

Expected values come from the fixture's literals by hand formulas, not the reader's helpers.
"""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path

import numpy as np
import pytest
from tests.helpers.nuscenes_fixture import (
    DANGLING,
    LYFT_QUIRKS,
    MISSING_BLOB,
    SENSOR_T,
    write_tiny_nuscenes,
)

from pedpnp.core.geometry import BEVGrid
from pedpnp.data.cache import DataFileError
from pedpnp.data.nuscenes.datamodule import NuScenesDataModule
from pedpnp.data.nuscenes.frames import scene_frames
from pedpnp.data.nuscenes.tables import NuScenesDB, NuScenesError

GRID = dict(x_min=-12.8, x_max=12.8, y_min=-12.8, y_max=12.8, resolution=0.4)
SPEC = dict(GRID, num_sweeps=2, horizon=2.0, dt=0.5)
VOXEL = dict(z_min=0.0, z_max=2.4, z_res=0.4)
SMOKE = BEVGrid(**GRID)
READER = "pedpnp.data.nuscenes"


def make_dm(root: Path, cache: Path, **kw) -> NuScenesDataModule:
    return NuScenesDataModule(spec=SPEC, voxel=VOXEL, root=str(root), cache_dir=str(cache), **kw)


def quirky(tmp_path: Path, *quirks: str) -> Path:
    return write_tiny_nuscenes(tmp_path / "db", quirks=quirks)


def sweeps_of(frame) -> set[int]:
    return {int(s) for s in np.unique(frame.points[:, 3])}


def warnings_of(caplog: pytest.LogCaptureFixture, text: str) -> list[str]:
    return [
        r.getMessage()
        for r in caplog.records
        if r.levelno == logging.WARNING and r.name.startswith(READER) and text in r.getMessage()
    ]


# ---------------------------------------------------------------------------------- sweeps


def test_dangling_prev_ends_the_chain_with_one_warning_per_scene(tmp_path, caplog):
    db = NuScenesDB(quirky(tmp_path, "dangling_prev"), "v1.0-mini")
    assert not set(DANGLING) & set(db.sample_data)
    with caplog.at_level(logging.WARNING, logger=READER):
        frames = scene_frames(db, "scene-0061", SMOKE, num_sweeps=3, num_future=4)
    # keyframes 0 and 1 reach back 2 sweeps; the prev of keyframes 2 and 3 names a missing record
    assert [sweeps_of(f) for f in frames] == [{0, 1, 2}, {0, 1, 2}, {0}, {0}]
    (msg,) = warnings_of(caplog, "scene-0061")
    assert "sample_data.json" in msg and all(t in msg for t in DANGLING)
    assert "fewer sweeps" in msg
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger=READER):
        scene_frames(db, "scene-0553", SMOKE, num_sweeps=3, num_future=4)
    assert not warnings_of(caplog, "sweep chain")  # an intact scene: no warning


def test_dangling_prev_through_the_datamodule_leaves_the_sweep_channels_empty(tmp_path, caplog):
    d = make_dm(quirky(tmp_path, "dangling_prev"), tmp_path / "cache")
    with caplog.at_level(logging.WARNING, logger=READER), pytest.warns(UserWarning):
        d.prepare_data(progress=False)  # the UserWarning: boston-seaport has no map
    assert len(warnings_of(caplog, "sweep chain")) == 1  # scene-0061 only
    ds = d.load("train")
    lidar = [ds[i].lidar for i in range(4)]  # scene-0061; channel = sweep * 6 + z bin
    assert all(x[6:].sum() > 0 for x in lidar[:2])
    assert all(x[6:].sum() == 0 and x[:6].sum() > 0 for x in lidar[2:])


# ---------------------------------------------------------------------------------- categories


def test_lyft_category_names_need_the_configured_pattern(tmp_path, caplog):
    root = quirky(tmp_path, "lyft_categories")
    with caplog.at_level(logging.WARNING, logger=READER):
        db = NuScenesDB(root, "v1.0-mini")  # default: human.pedestrian.*
    (msg,) = warnings_of(caplog, "match no category")
    assert "category.json" in msg and "'human.pedestrian.*'" in msg and "pedestrian" in msg
    assert db.pedestrians == {}
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger=READER):
        lyft = NuScenesDB(root, "v1.0-mini", ["pedestrian", "human.pedestrian.*", "ped*"])
    (msg,) = warnings_of(caplog, "match no category")
    assert "'human.pedestrian.*'" in msg and "'pedestrian'" not in msg and "'ped*'" not in msg
    f0 = scene_frames(lyft, "scene-0061", SMOKE, num_sweeps=2, num_future=4)[0]
    # the same pedestrians A and B as the nuScenes names give (test_datamodule.py)
    np.testing.assert_allclose(
        f0.gt_boxes,
        [[4.1, 2.3, math.pi / 2, 0.8, 0.6], [-5.0, -3.0, -math.pi / 2, 0.5, 0.5]],
        atol=1e-5,
    )
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger=READER):
        NuScenesDB(write_tiny_nuscenes(tmp_path / "nus"), "v1.0-mini")
    assert not warnings_of(caplog, "match no category")


def test_pedestrian_categories_config_key(nuscenes_root, tmp_path):
    from hydra import compose, initialize_config_dir
    from hydra.utils import instantiate

    from pedpnp.core.paths import CONF_DIR

    over = ["data=nuscenes", f"data.root={nuscenes_root}", f"data.cache_dir={tmp_path}"]
    with initialize_config_dir(version_base="1.3", config_dir=str(CONF_DIR)):
        default = compose("config", overrides=over)
        lyft = compose("config", overrides=[*over, "data.pedestrian_categories=[pedestrian]"])
    assert list(default.data.pedestrian_categories) == ["human.pedestrian.*"]
    d, ly = instantiate(default.data), instantiate(lyft.data)
    assert ly.pedestrian_categories == ("pedestrian",) and ly.root != d.root  # own cache
    with pytest.raises(ValueError, match=r"data\.pedestrian_categories"):
        make_dm(nuscenes_root, tmp_path, pedestrian_categories="pedestrian")


# ---------------------------------------------------------------------------------- point counts


def _in_box_count(root: Path, sd_token: str, ego: tuple[float, float, float], box: dict) -> int:
    """Hand count: the sweep's sensor points -> ego (sensor yaw -90 deg at SENSOR_T) -> global
    (ego x, y, yaw) -> the box frame; inside when within half its l, w, h."""
    pts = np.fromfile(root / "samples" / "LIDAR_TOP" / f"{sd_token}.pcd.bin", np.float32)
    sx, sy, sz = pts.reshape(-1, 5)[:, :3].T.astype(np.float64)
    ex, ey = sy + SENSOR_T[0], -sx + SENSOR_T[1]
    ez = sz + SENSOR_T[2]
    c, s = math.cos(ego[2]), math.sin(ego[2])
    gx, gy = ego[0] + c * ex - s * ey, ego[1] + s * ex + c * ey
    (bx, by, bz), yaw = box["translation"], 2 * math.atan2(box["rotation"][3], box["rotation"][0])
    w, length, h = box["size"]
    lx = math.cos(yaw) * (gx - bx) + math.sin(yaw) * (gy - by)
    ly = -math.sin(yaw) * (gx - bx) + math.cos(yaw) * (gy - by)
    inside = (np.abs(lx) <= length / 2) & (np.abs(ly) <= w / 2) & (np.abs(ez - bz) <= h / 2)
    return int(inside.sum())


def test_missing_num_lidar_pts_is_the_in_box_count_of_the_t0_sweep(tmp_path):
    root = quirky(tmp_path, "no_lidar_pts")
    db = NuScenesDB(root, "v1.0-mini")
    anns = json.loads((root / "v1.0-mini" / "sample_annotation.json").read_text())
    ann = {a["token"]: a for a in anns}
    assert all(a.get("num_lidar_pts", -1) == -1 for a in anns)
    assert not any("num_lidar_pts" in a for a in anns if a["token"].startswith("scene-0103"))
    # scene-0103: E (raised off the ground) holds no point, M holds the marker of the t0 sweep
    # only (the earlier sweeps' markers, same place, are not counted)
    frames = scene_frames(db, "scene-0103", SMOKE, num_sweeps=2, num_future=4)
    for k, f in enumerate(frames):
        np.testing.assert_array_equal(f.gt_num_points, [0, 1])
        for j, p in enumerate(("ped_e", "ped_m")):
            box = ann[f"scene-0103_{p}_a{k}"]
            want = _in_box_count(root, f"scene-0103_s{k}_lidar_0", (500.0, 600.0, 0.0), box)
            assert f.gt_num_points[j] == want
    # scene-0061 (ego at (100, 200 + k), yaw 90 deg + 0.1 k): A and B against the hand count
    frames = scene_frames(db, "scene-0061", SMOKE, num_sweeps=2, num_future=4)
    for k, f in enumerate(frames[:2]):
        ego = (100.0, 200.0 + k, math.pi / 2 + 0.1 * k)
        want = [
            _in_box_count(root, f"scene-0061_s{k}_lidar_0", ego, ann[f"scene-0061_{p}_a{k}"])
            for p in ("ped_a", "ped_b")
        ]
        np.testing.assert_array_equal(f.gt_num_points, want)
    assert (np.concatenate([f.gt_num_points for f in frames]) >= 0).all()


def test_a_lyft_like_database_prepares_with_pedestrian_categories(tmp_path, caplog):
    root = quirky(tmp_path, *LYFT_QUIRKS)
    assert not (root / "maps").exists()
    d = make_dm(root, tmp_path / "cache", pedestrian_categories=["pedestrian"])
    with (
        caplog.at_level(logging.WARNING, logger=READER),
        pytest.warns(UserWarning, match="map expansion not found"),
    ):
        d.prepare_data(progress=False)
    assert len(warnings_of(caplog, "sweep chain")) == 1
    assert not warnings_of(caplog, "match no category")
    train, val = d.load("train"), d.load("val")
    assert [len(f.gt_boxes) for f in train.frames[:4]] == [2, 2, 1, 1]  # A, B as in nuScenes
    assert all((f.gt_num_points >= 0).all() for f in train.frames)
    assert [f.gt_num_points.tolist() for f in val.frames] == [[0, 1]] * 4
    assert not any(f.map.any() for f in train.frames)


# ---------------------------------------------------------------------------------- errors


def test_reader_errors_are_data_file_errors_naming_file_and_record(tmp_path):
    assert issubclass(NuScenesError, DataFileError)
    root = quirky(tmp_path, "missing_blob")
    with pytest.raises(DataFileError) as err:
        make_dm(root, tmp_path / "cache").prepare_data(progress=False)
    assert f"{root / MISSING_BLOB}: LiDAR file missing" in str(err.value)
    assert "sample_data scene-0061_s1_lidar_4" in str(err.value)
    # a dangling ego_pose token: the table file, the token and the record that points at it
    path = root / "v1.0-mini" / "sample_data.json"
    rows = json.loads(path.read_text())
    sd = next(r for r in rows if r["token"] == "scene-0061_s0_lidar_0")
    sd["ego_pose_token"] = "ep_gone"
    path.write_text(json.dumps(rows))
    db = NuScenesDB(root, "v1.0-mini")
    with pytest.raises(
        NuScenesError, match=r"ego_pose\.json: no ego_pose 'ep_gone' \(sample_data scene-0061_s0"
    ):
        scene_frames(db, "scene-0061", SMOKE, num_sweeps=1, num_future=4)


def test_a_malformed_value_is_a_reader_error_naming_the_scene(tmp_path):
    root = write_tiny_nuscenes(tmp_path / "db")
    path = root / "v1.0-mini" / "sample_annotation.json"
    rows = json.loads(path.read_text())
    rows[0]["translation"] = [1.0, "x"]
    path.write_text(json.dumps(rows))
    db = NuScenesDB(root, "v1.0-mini")
    with pytest.raises(NuScenesError, match=r"v1\.0-mini: scene scene-0061: a malformed record"):
        scene_frames(db, "scene-0061", SMOKE, num_sweeps=1, num_future=4)
