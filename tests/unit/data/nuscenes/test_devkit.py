"""The SimTown export read by the official ``nuscenes-devkit`` agrees with pedpnp's nuScenes reader.

Same files, two readers: the devkit's sample order, ego and sensor poses, boxes in the sensor
frame (``get_sample_data``), point files (``LidarPointCloud.from_file``), ``points_in_box`` counts
and its ego-motion compensated multi-sweep cloud, against :class:`NuScenesDB` and
:func:`scene_frames`; and pedpnp's copy of the official scene splits against the devkit's.
Skipped without the devkit (an optional test dependency, see ``REASON``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pedpnp.core.geometry import quaternion_to_matrix, wrap_angle
from pedpnp.data.cache import POINT_QUANTUM, quantise
from pedpnp.data.nuscenes.export import DEFAULT_VERSION, export_simtown
from pedpnp.data.nuscenes.frames import scene_frames
from pedpnp.data.nuscenes.tables import DEVKIT_SPLITS, NuScenesDB, read_lidar
from pedpnp.data.simtown import SimConfig

REASON = (
    "nuscenes-devkit not installed: it is an optional test dependency that .ci/run installs with "
    "`pip install --no-deps nuscenes-devkit==1.2.0 pyquaternion==0.9.9 "
    "opencv-python-headless==4.13.0.92` (--no-deps: the devkit's own requirements pin numpy<2)"
)
nusc_mod = pytest.importorskip("nuscenes.nuscenes", reason=REASON)
data_classes = pytest.importorskip("nuscenes.utils.data_classes", reason=REASON)
geometry_utils = pytest.importorskip("nuscenes.utils.geometry_utils", reason=REASON)
pyquaternion = pytest.importorskip("pyquaternion", reason=REASON)

SEEDS = (7, 8)
CFG = SimConfig(
    frames_per_scene=2,
    frame_stride=1.0,
    num_sweeps=3,
    horizon=1.0,
    beams=16,
    azimuth_steps=360,
    num_pedestrians=30,
)
READ = {
    "num_sweeps": CFG.num_sweeps,
    "num_future": 2,
    "future_step": 1,
    "keyframe_stride": 1,
    "sweep_stride": 1,
    "min_point_range": 0.0,
}


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("simtown_nuscenes_devkit")
    export_simtown(out, CFG, SEEDS)
    return out


@pytest.fixture(scope="module")
def nusc(root: Path):
    return nusc_mod.NuScenes(version=DEFAULT_VERSION, dataroot=str(root), verbose=False)


@pytest.fixture(scope="module")
def db(root: Path) -> NuScenesDB:
    return NuScenesDB(root, DEFAULT_VERSION)


def keyframes(db: NuScenesDB):
    """``(scene name, keyframe index, sample record, LIDAR_TOP keyframe sample_data)``."""
    for name, scene in db.scenes.items():
        for k, s in enumerate(db.scene_samples[scene["token"]]):
            yield name, k, s, db.keyframe_lidar[s["token"]]


def test_same_scenes_and_samples_in_order(nusc, db):
    assert [s["name"] for s in nusc.scene] == list(db.scenes)
    for scene in nusc.scene:
        chain, tok = [], scene["first_sample_token"]
        while tok:
            chain.append(tok)
            tok = nusc.get("sample", tok)["next"]
        assert chain == [s["token"] for s in db.scene_samples[scene["token"]]]
        assert len(chain) == scene["nbr_samples"]
    for _, _, s, sd in keyframes(db):
        assert nusc.get("sample", s["token"])["data"] == {"LIDAR_TOP": sd["token"]}


def test_ego_and_sensor_poses(nusc, db):
    tm = geometry_utils.transform_matrix
    for sd in db.sample_data.values():
        rec = nusc.get("sample_data", sd["token"])
        pose = nusc.get("ego_pose", rec["ego_pose_token"])
        cs = nusc.get("calibrated_sensor", rec["calibrated_sensor_token"])
        for theirs, ours in ((pose, db.ego(sd)), (cs, db.sensor(sd))):
            m = tm(theirs["translation"], pyquaternion.Quaternion(theirs["rotation"]))
            np.testing.assert_allclose(m[:3, :3], ours.R, atol=1e-12)
            np.testing.assert_allclose(m[:3, 3], ours.t, atol=1e-12)


def test_points_and_points_in_box_counts(nusc, db):
    counted = 0
    for _, _, s, sd in keyframes(db):
        path, boxes, _ = nusc.get_sample_data(sd["token"])
        pc = data_classes.LidarPointCloud.from_file(path)
        np.testing.assert_array_equal(pc.points, read_lidar(Path(path))[:, :4].T)
        anns = {a["token"]: a for a in db.pedestrians.get(s["token"], [])}
        assert sorted(b.token for b in boxes) == sorted(anns)
        for b in boxes:
            n = int(geometry_utils.points_in_box(b, pc.points[:3]).sum())
            assert n == anns[b.token]["num_lidar_pts"], b.token
            counted += n
    assert counted > 50


def test_boxes_in_the_sensor_frame(nusc, db):
    """The devkit's sensor-frame boxes against (a) the annotations taken global -> sensor with
    pedpnp's transforms and (b) the reader's frames' ``gt_boxes`` (t0 ego frame)."""
    frames = {name: scene_frames(db, name, CFG.grid, **READ) for name in db.scenes}
    labelled = 0
    for name, k, s, sd in keyframes(db):
        to_sensor = (db.ego(sd) @ db.sensor(sd)).inverse()
        _, boxes, _ = nusc.get_sample_data(sd["token"])
        anns = {a["token"]: a for a in db.pedestrians.get(s["token"], [])}
        for b in boxes:
            a = anns[b.token]
            np.testing.assert_allclose(
                b.center, to_sensor.apply(np.array(a["translation"])), atol=1e-9
            )
            r = to_sensor.R @ quaternion_to_matrix(a["rotation"])
            np.testing.assert_allclose(b.rotation_matrix, r, atol=1e-9)
            np.testing.assert_allclose(b.wlh, a["size"], atol=0)
        frame = frames[name][k]
        inst = sorted(
            {
                a["instance_token"]
                for x in db.scene_samples[db.scenes[name]["token"]]
                for a in db.pedestrians.get(x["token"], [])
            }
        )
        by_inst = {nusc.get("sample_annotation", b.token)["instance_token"]: b for b in boxes}
        sensor = db.sensor(sd)
        for j, tid in enumerate(frame.extras["track_id"]):
            b = by_inst[inst[tid]]
            centre = sensor.apply(b.center)
            forward = (sensor.R @ b.rotation_matrix)[:, 0]
            got = frame.gt_boxes[j]
            np.testing.assert_allclose(got[:2], centre[:2], atol=1e-4)
            assert abs(wrap_angle(got[2] - np.arctan2(forward[1], forward[0]))) < 1e-5
            np.testing.assert_allclose(got[3:], [b.wlh[1], b.wlh[0]], rtol=1e-6)  # length, width
            labelled += 1
    assert labelled > 10


def test_multisweep_cloud_matches_the_readers_frame(nusc, db):
    """The devkit's ego-motion compensation (``from_file_multisweep``, keyframe sensor frame)
    taken to the ego frame, cropped to the grid and snapped as the reader does; float32
    arithmetic on both sides can move a coordinate by one 5 mm quantum, rarely."""
    grid = CFG.grid
    for name in db.scenes:
        frames = scene_frames(db, name, CFG.grid, **READ)
        for k, s in enumerate(db.scene_samples[db.scenes[name]["token"]]):
            sd = db.keyframe_lidar[s["token"]]
            pc, times = data_classes.LidarPointCloud.from_file_multisweep(
                nusc, nusc.get("sample", s["token"]), "LIDAR_TOP", "LIDAR_TOP", CFG.num_sweeps, 0.0
            )
            xyz = db.sensor(sd).apply(pc.points[:3].T.astype(np.float64))
            sweep = np.round(times[0] / CFG.sweep_dt).astype(int)
            inside = grid.contains(xyz[:, :2])
            xyz, sweep = quantise(xyz[inside]), sweep[inside]
            inside = grid.contains(xyz[:, :2])
            xyz, sweep = xyz[inside], sweep[inside]
            ours = frames[k].points
            assert sorted(set(sweep.tolist())) == sorted(set(ours[:, 3].astype(int).tolist()))
            for j in set(sweep.tolist()):
                got, want = ours[ours[:, 3] == j, :3], xyz[sweep == j]
                assert len(got) == len(want) > 500, (name, k, j)
                diff = np.abs(got - want)
                assert diff.max() <= POINT_QUANTUM * 1.001, (name, k, j)
                assert (diff == 0).mean() > 0.99, (name, k, j)


def test_scene_splits_are_the_devkits():
    """:data:`DEVKIT_SPLITS` (reproduced in pedpnp) equal the devkit's own lists, in order."""
    splits = pytest.importorskip("nuscenes.utils.splits", reason=REASON)
    theirs = splits.create_splits_scenes(verbose=False)
    for name, scenes in DEVKIT_SPLITS.items():
        assert theirs[name] == scenes, name
