"""nuScenes reader on the tiny database of ``nuscenes_fixture.py``: every transform pinned by hand.

Expected values are computed here from the fixture's literals (its docstring), not by the reader's
own helpers. Grid: the smoke scale's 25.6 m square at 0.4 m, 6 height bins of 0.4 m, 2 sweeps,
4 future steps of 0.5 s.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from tests.helpers.runs import run_env

from pedpnp.core.geometry import BEVGrid
from pedpnp.data.nuscenes.datamodule import NuScenesDataModule
from pedpnp.data.nuscenes.frames import scene_frames
from pedpnp.data.nuscenes.maps import MAP_CHANNELS
from pedpnp.data.nuscenes.tables import NuScenesDB, NuScenesError
from pedpnp.data.types import collate

GRID = dict(x_min=-12.8, x_max=12.8, y_min=-12.8, y_max=12.8, resolution=0.4)
SPEC = dict(GRID, num_sweeps=2, horizon=2.0, dt=0.5)
VOXEL = dict(z_min=0.0, z_max=2.4, z_res=0.4)
SMOKE = BEVGrid(**GRID)
CH = {name: i for i, name in enumerate(MAP_CHANNELS)}


def make_dm(root: Path, cache: Path, **kw) -> NuScenesDataModule:
    return NuScenesDataModule(spec=SPEC, voxel=VOXEL, root=str(root), cache_dir=str(cache), **kw)


@pytest.fixture(scope="module")
def dm(nuscenes_root: Path, tmp_path_factory: pytest.TempPathFactory) -> NuScenesDataModule:
    d = make_dm(nuscenes_root, tmp_path_factory.mktemp("cache"))
    with pytest.warns(UserWarning, match="boston-seaport"):
        d.prepare_data(progress=False)
    return d


def ego_xy(px: float, py: float, ex: float, ey: float, yaw: float) -> tuple[float, float]:
    """Global (px, py) into the frame of an ego at (ex, ey) with heading yaw (hand formula)."""
    dx, dy = px - ex, py - ey
    return math.cos(yaw) * dx + math.sin(yaw) * dy, -math.sin(yaw) * dx + math.cos(yaw) * dy


# ---------------------------------------------------------------------------------- splits


def test_mini_split_choice_and_limits(nuscenes_root, tmp_path):
    d = make_dm(nuscenes_root, tmp_path)
    assert d.splits == {
        "train": ["scene-0061", "scene-0553"],  # the fixture's mini_train scenes
        "val": ["scene-0103"],
        "test": ["scene-0103"],  # test = val by default
    }
    d = make_dm(nuscenes_root, tmp_path, splits={"train": [0, 1]})
    assert d.splits["train"] == ["scene-0061"]
    assert d.scene_files("train")[0].name == "scene_000061.npz"


# ---------------------------------------------------------------------------------- transforms


def test_box_at_known_global_pose_lands_at_the_right_ego_pixel(dm):
    frames = dm.load("train").frames
    f0 = frames[0]
    assert f0.meta["source"] == "scene-0061" and f0.meta["t0_step"] == 0
    # A at global (97.7, 204.1), yaw 180 deg; ego at (100, 200), yaw 90 deg -> ego (4.1, 2.3),
    # heading 90 deg; B at (103, 195) yaw 0 -> ego (-5, -3), heading -90 deg. D (outside the
    # grid) and the car are not labelled.
    np.testing.assert_allclose(
        f0.gt_boxes,
        [[4.1, 2.3, math.pi / 2, 0.8, 0.6], [-5.0, -3.0, -math.pi / 2, 0.5, 0.5]],
        atol=1e-5,
    )
    # row = floor((2.3 + 12.8) / 0.4) = 37, col = floor((4.1 + 12.8) / 0.4) = 42
    np.testing.assert_array_equal(SMOKE.pixel_index(f0.gt_boxes[:, :2]), [[37, 42], [24, 19]])
    np.testing.assert_array_equal(f0.gt_num_points, [17, 0])
    # keyframe 1: ego (100, 201), yaw 90 deg + 0.1 rad; A at (97.7, 205.1)
    f1 = frames[1]
    yaw = math.pi / 2 + 0.1
    x, y = ego_xy(97.7, 205.1, 100.0, 201.0, yaw)
    np.testing.assert_allclose(f1.gt_boxes[0, :3], [x, y, math.pi - yaw], atol=1e-5)
    assert f1.meta["ego_pose_world"] == pytest.approx([100.0, 201.0, yaw])


def test_point_at_known_sensor_position_lands_in_the_right_voxel(dm):
    f0 = dm.load("train").frames[0]
    # marker (2.1, 5.1, -0.9) in the sensor frame; sensor yaw -90 deg at (1, 0, 1.8) -> ego
    # (6.1, -2.1, 0.9). The sweep 50 ms earlier had the ego 0.4 m further back (global y 199.6,
    # same yaw), so the same sensor point sits 0.4 m nearer in the t0 frame: (5.7, -2.1, 0.9).
    marker = f0.points[np.abs(f0.points[:, 2] - 0.9) < 0.01]
    np.testing.assert_allclose(
        marker[np.argsort(marker[:, 3])], [[6.1, -2.1, 0.9, 0], [5.7, -2.1, 0.9, 1]], atol=0.003
    )
    lidar = dm.load("train")[0].lidar  # (Z * S, H, W) = (6 * 2, 64, 64)
    assert lidar.shape == (12, 64, 64)
    # z bin floor(0.9 / 0.4) = 2; row floor(10.7 / 0.4) = 26; cols floor(18.9 / 0.4) = 47 and
    # floor(18.5 / 0.4) = 46; channel = sweep * 6 + z
    assert lidar[2, 26, 47] == 1 and lidar[8, 26, 46] == 1
    assert lidar[2, 26, 46] == 0 and lidar[8, 26, 47] == 0
    # the near point (0.3, 0.2, -0.5) -> ego (1.2, -0.3, 1.3) is inside 1 m of the sensor: dropped
    near = np.all(np.abs(f0.points[:, :3] - [1.2, -0.3, 1.3]) < 0.01, axis=1)
    assert not near.any()
    # ground points (z = -1.75 in the sensor frame) are at z = 0.05 in the ego frame
    assert (np.abs(f0.points[:, 2] - 0.05) < 0.003).sum() >= 40


def test_ego_motion_compensation_under_rotation_and_min_range(nuscenes_root):
    db = NuScenesDB(nuscenes_root, "v1.0-mini")
    frames = scene_frames(db, "scene-0061", SMOKE, num_sweeps=3, num_future=4, min_point_range=0.0)
    f1 = frames[1]
    # keyframe 1: ego (100, 201), yaw 1.6708; earlier sweeps at y 200.6 and 200.2, same yaw.
    # The sensor marker at ego (6.1, -2.1) of a sweep -> global -> t0 frame (hand formula).
    yaw = math.pi / 2 + 0.1
    for s, ey in enumerate((201.0, 200.6, 200.2)):
        gx = 100.0 + math.cos(yaw) * 6.1 - math.sin(yaw) * -2.1
        gy = ey + math.sin(yaw) * 6.1 + math.cos(yaw) * -2.1
        want = ego_xy(gx, gy, 100.0, 201.0, yaw)
        pts = f1.points[f1.points[:, 3] == s]
        hit = np.all(np.abs(pts[:, :3] - [*want, 0.9]) < 0.004, axis=1)
        assert hit.sum() == 1, (s, want)
    # with min_point_range = 0 the near point is kept, in every sweep
    near = np.all(np.abs(frames[0].points[:, :3] - [1.2, -0.3, 1.3]) < 0.004, axis=1)
    assert near.sum() == 1  # sweep 0 only: earlier sweeps shift it by 0.4 and 0.8 m
    assert set(np.unique(frames[0].points[:, 3])) == {0.0, 1.0, 2.0}


# ---------------------------------------------------------------------------------- labels


def test_futures_and_valid_mask_for_a_track_that_ends_early(dm):
    frames = dm.load("train").frames
    f0 = frames[0]
    # A: keyframes 1..3 at (97.7, 205.1 + j); keyframe 4 does not exist -> invalid, repeats the
    # last valid position. In the t0 frame (ego (100, 200), yaw 90 deg): (4.1 + j + 1, 2.3).
    np.testing.assert_allclose(
        f0.gt_future[0], [[5.1, 2.3], [6.1, 2.3], [7.1, 2.3], [7.1, 2.3]], atol=1e-5
    )
    np.testing.assert_array_equal(f0.gt_future_valid[0], [True, True, True, False])
    # B: annotated at keyframes 0 and 1 only -> one valid step at (103.5, 195) = ego (-5, -3.5)
    np.testing.assert_allclose(f0.gt_future[1], [[-5.0, -3.5]] * 4, atol=1e-5)
    np.testing.assert_array_equal(f0.gt_future_valid[1], [True, False, False, False])
    # keyframe 1: B has no future at all; keyframe 3: the scene ends
    np.testing.assert_array_equal(
        frames[1].gt_future_valid, [[True, True, False, False], [False] * 4]
    )
    assert not frames[3].gt_future_valid.any() and len(frames[3].gt_boxes) == 1
    # the occupancy targets follow the valid futures on the scene grid (1.6 m cells)
    occ = dm.load("train")[0].occupancy
    scene = dm.scene_grid
    a1 = scene.pixel_index(np.array([5.1, 2.3]))
    b1 = scene.pixel_index(np.array([-5.0, -3.5]))
    assert occ.shape == (4, 16, 16)
    assert occ[0, a1[0], a1[1]] == 1 and occ[0, b1[0], b1[1]] == 1
    assert occ[1, b1[0], b1[1]] == 0  # B's track ended
    assert occ.sum(dim=(1, 2)).tolist() == [2, 1, 1, 0]


def test_frames_without_pedestrians_work(dm):
    ds = dm.load("train")
    empty = [i for i, f in enumerate(ds.frames) if f.meta["source"] == "scene-0553"]
    assert len(empty) == 4
    fr = ds[empty[0]]
    assert fr.gt_boxes.shape == (0, 5) and fr.gt_future.shape == (0, 4, 2)
    assert fr.gt_future_valid.shape == (0, 4) and fr.gt_num_points.shape == (0,)
    assert fr.occupancy.sum() == 0 and fr.lidar.sum() > 0
    batch = collate([ds[0], fr])
    assert batch.gt_boxes.shape == (2, 5) and batch.batch_idx.tolist() == [0, 0]
    assert batch.lidar.shape == (2, 12, 64, 64) and batch.map.shape == (
        2,
        len(MAP_CHANNELS),
        64,
        64,
    )


# ---------------------------------------------------------------------------------- map


def test_map_polygons_and_lines_land_at_the_right_ego_pixels(dm):
    m = dm.load("train").frames[0].map  # ego (100, 200), yaw 90 deg: ego x = gy - 200, y = 100 - gx
    assert m.shape == (len(MAP_CHANNELS), 64, 64) and m.dtype == np.uint8
    # walkway x 96..98, y 206..208 -> ego x 6..8, y 2..4 -> cols 47..51, rows 37..41
    want = np.zeros((64, 64), np.uint8)
    want[37:42, 47:52] = 1
    np.testing.assert_array_equal(m[CH["walkway"]], want)
    # drivable area covers the whole grid except its hole: x 104..108, y 196..204 -> ego x -4..4,
    # y -8..-4 -> cols 22..41, rows 12..21 (orientation of exterior and hole normalised)
    want = np.ones((64, 64), np.uint8)
    want[12:22, 22:42] = 0
    np.testing.assert_array_equal(m[CH["drivable_area"]], want)
    # the intersection x 99.1..100.9, y 199.1..200.9 -> ego x, y -0.9..0.9 -> cells 30..33
    inter = np.argwhere(m[CH["intersection"]])
    assert (
        inter.min(0).tolist() == [30, 30] and inter.max(0).tolist() == [33, 33] and len(inter) == 16
    )
    assert (m[CH["road_segment"]] >= m[CH["intersection"]]).all() and m[
        CH["road_segment"]
    ].sum() > 16
    # lane divider (90.2, 200.2) -> (90.2, 209.8): ego x 0.2..9.8 at y = 9.8 -> row 56, cols 32..56
    want = np.zeros((64, 64), np.uint8)
    want[56, 32:57] = 1
    np.testing.assert_array_equal(m[CH["lane_divider"]], want)
    for ch in MAP_CHANNELS:
        assert m[CH[ch]].any(), ch
    assert dm.load("train").frames[0].meta["map_channels"] == list(MAP_CHANNELS)


def test_missing_map_expansion_warns_and_gives_empty_channels(nuscenes_root, tmp_path):
    d = make_dm(nuscenes_root, tmp_path)
    with pytest.warns(
        UserWarning, match=r"maps/expansion/boston-seaport\.json: nuScenes map expansion not found"
    ):
        frames = d.build_scene("scene-0103")
    assert all(not f.map.any() and f.map.shape == (13, 64, 64) for f in frames)
    assert frames[0].meta["map_available"] is False
    np.testing.assert_allclose(
        frames[0].gt_boxes[:, :2], [[3.0, 1.0]], atol=1e-5
    )  # labels still there


# ---------------------------------------------------------------------------------- errors


def test_missing_table_names_the_file(nuscenes_copy, tmp_path):
    (nuscenes_copy / "v1.0-mini" / "instance.json").unlink()
    with pytest.raises(NuScenesError, match=r"v1\.0-mini/instance\.json: nuScenes table missing"):
        make_dm(nuscenes_copy, tmp_path)


def test_malformed_table_names_the_file(nuscenes_root, nuscenes_copy, tmp_path):
    sample = nuscenes_copy / "v1.0-mini" / "sample.json"
    sample.write_text('[{"token": "x",')
    d = make_dm(nuscenes_copy, tmp_path)
    with pytest.raises(NuScenesError, match=r"sample\.json: not valid JSON"):
        d.prepare_data(progress=False)
    sample.write_bytes((nuscenes_root / "v1.0-mini" / "sample.json").read_bytes())
    rows = json.loads((nuscenes_copy / "v1.0-mini" / "ego_pose.json").read_text())
    del rows[3]["rotation"]
    (nuscenes_copy / "v1.0-mini" / "ego_pose.json").write_text(json.dumps(rows))
    with pytest.raises(NuScenesError, match=r"ego_pose\.json: record 3 lacks columns"):
        NuScenesDB(nuscenes_copy, "v1.0-mini")


def test_truncated_and_missing_pcd_name_the_file(nuscenes_copy, tmp_path):
    pcd = nuscenes_copy / "samples" / "LIDAR_TOP" / "scene-0061_s2_lidar_0.pcd.bin"
    pcd.write_bytes(pcd.read_bytes()[:30])
    d = make_dm(nuscenes_copy, tmp_path)
    with pytest.raises(
        NuScenesError, match=r"scene-0061_s2_lidar_0\.pcd\.bin: truncated LiDAR file: 30 bytes"
    ):
        d.prepare_data(progress=False)
    assert not list((d.root / "train").glob("scene_*.npz"))  # nothing half-written
    pcd.unlink()
    with pytest.raises(NuScenesError, match=r"scene-0061_s2_lidar_0\.pcd\.bin: LiDAR file missing"):
        make_dm(nuscenes_copy, tmp_path).prepare_data(progress=False)


def test_duplicate_tokens_and_an_empty_pcd_are_refused(nuscenes_copy, tmp_path):
    version = nuscenes_copy / "v1.0-mini"
    for table in ("sample_annotation", "sample"):
        path = version / f"{table}.json"
        original = path.read_text()
        rows = json.loads(original)
        twin = dict(rows[0])
        if "translation" in twin:  # the same token, moved 5 m
            twin["translation"] = [twin["translation"][0] + 5.0, *twin["translation"][1:]]
        path.write_text(json.dumps([*rows, twin]))
        token = rows[0]["token"]
        with pytest.raises(
            NuScenesError,
            match=rf"{table}\.json: duplicate token '{token}' \(records 0 and {len(rows)}\)",
        ):
            NuScenesDB(nuscenes_copy, "v1.0-mini")
        path.write_text(original)
    NuScenesDB(nuscenes_copy, "v1.0-mini")  # the restored tables read
    pcd = nuscenes_copy / "samples" / "LIDAR_TOP" / "scene-0061_s2_lidar_0.pcd.bin"
    pcd.write_bytes(b"")
    with pytest.raises(NuScenesError, match=r"lidar_0\.pcd\.bin: empty LiDAR file \(0 bytes\)"):
        make_dm(nuscenes_copy, tmp_path).prepare_data(progress=False)


def test_wrong_version_and_missing_root(nuscenes_root, tmp_path):
    with pytest.raises(
        NuScenesError, match=r"v1\.0-trainval: no such nuScenes version folder.*found: v1\.0-mini"
    ):
        make_dm(nuscenes_root, tmp_path, version="v1.0-trainval")
    with pytest.raises(ValueError, match=r"data\.root is not set"):
        NuScenesDataModule(spec=SPEC, voxel=VOXEL, root=None)
    with pytest.raises(NuScenesError, match="none of the 1 scenes of split train"):
        make_dm(nuscenes_root, tmp_path, scene_splits={"train": ["scene-9999"]})


# ---------------------------------------------------------------------------------- cache


def test_cache_manifest_resume_and_no_table_reads(dm, monkeypatch):
    man = json.loads((dm.root / "train" / "manifest.json").read_text())
    assert man["frame_count"] == 8 and man["pedestrian_count"] == 2 + 2 + 1 + 1
    assert man["scenes"] == ["scene-0061", "scene-0553"] and set(man["files"]) == {
        "scene_000061.npz",
        "scene_000553.npz",
    }
    assert (dm.root / "test" / "scene_000103.npz").read_bytes() == (
        dm.root / "val" / "scene_000103.npz"
    ).read_bytes()

    def boom(*a, **k):
        raise AssertionError("tables re-read")

    monkeypatch.setattr("pedpnp.data.nuscenes.datamodule.NuScenesDB", boom)
    fresh = make_dm(dm.data_root, dm.root.parents[1])
    assert fresh.root == dm.root
    fresh.prepare_data(progress=False)  # complete: no table is read
    keep = dm.root / "train" / "scene_000553.npz"
    before = keep.stat().st_mtime_ns
    (dm.root / "train" / "scene_000061.npz").unlink()
    monkeypatch.undo()
    fresh.prepare_data(progress=False)  # resume: only the missing scene is rebuilt
    assert (dm.root / "train" / "scene_000061.npz").is_file() and keep.stat().st_mtime_ns == before
    other = NuScenesDataModule(
        spec=dict(SPEC, num_sweeps=3),
        voxel=VOXEL,
        root=str(dm.data_root),
        cache_dir=str(dm.root.parents[1]),
    )
    assert other.root != dm.root  # a changed config gets its own folder


# ---------------------------------------------------------------------------------- config


def test_hydra_config_sets_the_papers_nuscenes_grid(nuscenes_root, tmp_path):
    from hydra import compose, initialize_config_dir
    from hydra.utils import instantiate

    from pedpnp.cli.train import CONF_DIR
    from pedpnp.runs.config_check import check_config

    over = [f"data.root={nuscenes_root}", f"data.cache_dir={tmp_path}"]
    with initialize_config_dir(version_base="1.3", config_dir=str(CONF_DIR)):
        paper = compose("config", overrides=["data=nuscenes", "scale=paper", *over])
        cpu = compose("config", overrides=["data=nuscenes", *over])
        none = compose("config", overrides=["data=nuscenes"])
    check_config(paper)
    d = instantiate(paper.data)
    assert d.input_grid == BEVGrid(-40.0, 40.0, -40.0, 40.0, 0.1) and d.input_grid.shape == (
        800,
        800,
    )
    assert d.scene_grid.shape == (200, 200) and d.scene_grid.resolution == pytest.approx(0.4)
    assert d.voxelizer.z_res == pytest.approx(0.2) and d.voxelizer.channels == 16 * 10
    assert d.num_steps == 8 and d.map_channels == 13  # 4 s at 2 Hz
    c = instantiate(cpu.data)
    assert c.input_grid.shape == (160, 160) and c.num_steps == 8 and c.voxelizer.num_sweeps == 5
    assert none.data.root is None  # required: the constructor names it (see the error test)


@pytest.mark.slow
def test_train_end_to_end_on_the_fixture(nuscenes_root, tmp_path):
    import mlflow

    env = run_env(tmp_path)
    cmd = [
        sys.executable,
        "-m",
        "pedpnp.train",
        "data=nuscenes",
        f"data.root={nuscenes_root}",
        "scale=smoke",
    ]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    elapsed = time.perf_counter() - t0
    assert proc.returncode == 0, proc.stderr[-4000:]
    client = mlflow.MlflowClient(tracking_uri=f"sqlite:///{tmp_path}/mlflow.db")
    runs = client.search_runs([client.get_experiment_by_name("pedpnp").experiment_id])
    assert len(runs) == 1 and runs[0].info.status == "FINISHED"
    assert (
        runs[0].data.params["data._target_"] == "pedpnp.data.nuscenes.datamodule.NuScenesDataModule"
    )
    assert 0.0 <= runs[0].data.metrics["test/scene_avg_map"] <= 1.0
    assert (tmp_path / "cache" / "nuscenes").is_dir()
    print(f"train end to end: {elapsed:.1f} s")


def test_train_without_root_is_one_config_error(tmp_path):
    env = run_env(tmp_path)
    env.pop("PEDPNP_NUSCENES_ROOT", None)
    proc = subprocess.run(
        [sys.executable, "-m", "pedpnp.train", "data=nuscenes", "scale=smoke"],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "config error: data.root is not set" in proc.stderr + proc.stdout
    assert not (tmp_path / "mlflow.db").exists()


def test_torch_frames_have_contract_dtypes(dm):
    fr = dm.load("val")[0]
    assert fr.lidar.dtype == torch.float32 and fr.map.dtype == torch.float32
    assert fr.gt_future_valid.dtype == torch.bool and fr.gt_num_points.dtype == torch.int64
    assert fr.meta["dataset"] == "nuscenes" and fr.meta["scene_id"] == 103
