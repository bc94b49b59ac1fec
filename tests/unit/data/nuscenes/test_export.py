"""The SimTown -> nuScenes export (``pedpnp.data.nuscenes.export``) read back by pedpnp's own reader.

Two small SimTown scenes are exported, read with :func:`~pedpnp.data.nuscenes.frames.scene_frames`
and compared with :func:`~pedpnp.data.simtown.simulate_scene` of the same seeds: boxes and
futures in the t0 ego frame, every sweep's points, the ego poses. The exporter places each
scene's world at a yawed global offset (:func:`scene_origin`) and mounts LIDAR_TOP yawed -90 deg,
so a wrong yaw sign or quaternion order, a missing transform or a sensor-frame mistake moves boxes
or points by metres. The tables' token chains, ``num_lidar_pts`` (against a brute-force count on
the files) and the (width, length, height) size order (on an export with length != width: SimTown
pedestrians are round) are checked on the files.
"""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import pytest

from pedpnp.cli.export_nuscenes import main
from pedpnp.core.geometry import wrap_angle
from pedpnp.data.cache import POINT_QUANTUM
from pedpnp.data.nuscenes.export import (
    DEFAULT_VERSION,
    STEP_US,
    compose,
    instance_token,
    scene_origin,
    simtown_scene,
    write_database,
)
from pedpnp.data.nuscenes.frames import scene_frames
from pedpnp.data.nuscenes.tables import KEYFRAME_DT, NuScenesDB, points_in_box, read_lidar
from pedpnp.data.simtown import SimConfig, simulate_scene
from pedpnp.data.simtown.generate import simulate_world
from pedpnp.data.types import RawFrame

SEEDS = (3, 4)
CFG = SimConfig(
    frames_per_scene=3,
    frame_stride=1.0,
    num_sweeps=3,
    horizon=1.0,
    dt=0.5,
    beams=16,
    azimuth_steps=360,
    num_pedestrians=30,
)
#: Reader options that put SimTown's frames on the exported keyframes and sweeps.
READ = {
    "num_sweeps": CFG.num_sweeps,
    "num_future": round(CFG.horizon / CFG.dt),
    "future_step": round(CFG.dt / KEYFRAME_DT),
    "keyframe_stride": round(CFG.frame_stride / KEYFRAME_DT),
    "sweep_stride": round(CFG.sweep_dt / 0.1),
    "min_point_range": 0.0,
}


def name_of(seed: int) -> str:
    return f"scene-{seed:04d}"


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("simtown_nuscenes")
    write_database(out, (simtown_scene(CFG, s, i) for i, s in enumerate(SEEDS)))
    return out


@pytest.fixture(scope="module")
def db(root: Path) -> NuScenesDB:
    return NuScenesDB(root, DEFAULT_VERSION)


@pytest.fixture(scope="module")
def tables(root: Path) -> dict[str, list[dict]]:
    folder = root / DEFAULT_VERSION
    return {p.stem: json.loads(p.read_text()) for p in sorted(folder.glob("*.json"))}


@pytest.fixture(scope="module")
def frame_pairs(db: NuScenesDB) -> list[tuple[int, int, RawFrame, RawFrame]]:
    """``(seed, frame, read back, SimTown)`` for every SimTown frame of every scene."""
    out = []
    for seed in SEEDS:
        ours = scene_frames(db, name_of(seed), CFG.grid, **READ)
        ref = simulate_scene(CFG, seed)
        assert len(ours) >= len(ref)  # the export also holds keyframes up to the horizon's end
        out.extend((seed, f, ours[f], ref[f]) for f in range(len(ref)))
    return out


def track_ids(db: NuScenesDB, seed: int, frame: RawFrame) -> np.ndarray:
    """SimTown pedestrian indices of a read-back frame's actors (its ``track_id`` indexes the
    scene's pedestrian instance tokens, sorted)."""
    name = name_of(seed)
    samples = db.scene_samples[db.scenes[name]["token"]]
    inst = sorted(
        {a["instance_token"] for s in samples for a in db.pedestrians.get(s["token"], [])}
    )
    by_token = {instance_token(name, i): i for i in range(CFG.num_pedestrians * 20)}
    return np.array([by_token[inst[j]] for j in frame.extras["track_id"]], int)


def test_boxes_and_futures_match_simtown(db, frame_pairs):
    labelled = 0
    for seed, f, ours, ref in frame_pairs:
        ids = track_ids(db, seed, ours)
        assert sorted(ids.tolist()) == sorted(ref.extras["track_id"].tolist()), (seed, f)
        a, b = np.argsort(ids), np.argsort(ref.extras["track_id"])
        box, want = ours.gt_boxes[a], ref.gt_boxes[b]
        np.testing.assert_allclose(box[:, :2], want[:, :2], atol=1e-4)
        np.testing.assert_allclose(wrap_angle(box[:, 2] - want[:, 2]), 0.0, atol=1e-5)
        np.testing.assert_allclose(box[:, 3:], want[:, 3:], atol=1e-6)  # length, width
        valid = ref.gt_future_valid[b]
        np.testing.assert_array_equal(ours.gt_future_valid[a], valid)
        np.testing.assert_allclose(ours.gt_future[a][valid], ref.gt_future[b][valid], atol=1e-4)
        labelled += len(ids)
    assert labelled > 30  # not vacuous


def test_every_sweep_matches_simtown(frame_pairs):
    """Each sweep's points in the t0 ego frame. Both sides snap to the 5 mm cache lattice, and the
    float32 sensor-frame round trip (~1e-5 m) can carry a coordinate lying that close to a
    half-quantum over it: such a coordinate differs by one quantum; all others are equal."""
    for seed, f, ours, ref in frame_pairs:
        for k in range(CFG.num_sweeps):
            got, want = ours.points[ours.points[:, 3] == k], ref.points[ref.points[:, 3] == k]
            assert len(got) == len(want) > 1000, (seed, f, k)
            diff = np.abs(got[:, :3] - want[:, :3])
            assert diff.max() <= POINT_QUANTUM * 1.001, (seed, f, k)
            assert (diff == 0).mean() > 0.999, (seed, f, k)


def test_ego_poses_are_simtowns_in_the_global_frame(frame_pairs):
    for seed, f, ours, ref in frame_pairs:
        want = compose(scene_origin(SEEDS.index(seed)), np.array(ref.meta["ego_pose_world"]))
        got = np.array(ours.meta["ego_pose_world"])
        np.testing.assert_allclose(got[:2], want[:2], atol=1e-9, err_msg=f"{seed} {f}")
        assert abs(wrap_angle(got[2] - want[2])) < 1e-9


def test_lidar_files_are_sensor_frame_x_y_z_intensity_ring(db):
    """Ring = beam: each point's elevation seen from the sensor origin is its beam's (the rays
    start there), which holds only in the sensor frame at the right height."""
    beams = CFG.lidar.beam_elevations()
    for sd in list(db.sample_data.values())[::7]:
        pts = read_lidar(db.root / sd["filename"])
        ring = pts[:, 4].astype(int)
        np.testing.assert_array_equal(pts[:, 4], ring)
        assert ring.min() >= 0 and ring.max() < len(beams)
        assert (pts[:, 3] == 0).all()
        elev = np.degrees(np.arctan2(pts[:, 2], np.hypot(pts[:, 0], pts[:, 1])))
        np.testing.assert_allclose(elev, beams[ring], atol=1e-3)


def brute_force_counts(db: NuScenesDB) -> list[tuple[dict, int]]:
    """``(annotation, points of its keyframe sweep in its box)`` for every annotation."""
    out = []
    for sample_token, anns in db.pedestrians.items():
        sd = db.keyframe_lidar[sample_token]
        raw = read_lidar(db.root / sd["filename"])[:, :3].astype(np.float64)
        xyz = (db.ego(sd) @ db.sensor(sd)).apply(raw)
        out.extend((a, points_in_box(xyz, a)) for a in anns)
    return out


def test_num_lidar_pts_is_the_brute_force_count(db):
    pairs = brute_force_counts(db)
    got = np.array([a["num_lidar_pts"] for a, _ in pairs])
    want = np.array([n for _, n in pairs])
    np.testing.assert_array_equal(got, want)
    assert (want > 0).sum() > 20


def test_boxes_stand_on_the_ground_with_simtowns_sizes(db):
    """The reader is 2D; the 3D box (which ``num_lidar_pts`` counts in) is checked here: size
    (2r, 2r, h) of SimTown's cylinder, bottom face on the ground (z = 0)."""
    for seed in SEEDS:
        peds = simulate_world(CFG, seed)[1]
        name = name_of(seed)
        want = {
            instance_token(name, i): [2 * r, 2 * r, h]
            for i, (r, h) in enumerate(zip(peds.radius, peds.height, strict=True))
        }
        samples = db.scene_samples[db.scenes[name]["token"]]
        anns = [a for s in samples for a in db.pedestrians.get(s["token"], [])]
        assert anns
        for a in anns:
            np.testing.assert_allclose(a["size"], want[a["instance_token"]], rtol=1e-12)
            assert abs(a["translation"][2] - a["size"][2] / 2) < 1e-12


def test_reader_counts_are_the_tables(db, frame_pairs):
    """The frames' ``gt_num_points`` are the annotations' ``num_lidar_pts`` of their keyframe."""
    for seed, _, ours, _ in frame_pairs:
        anns = {
            a["instance_token"]: a["num_lidar_pts"]
            for a in db.pedestrians[ours.meta["sample_token"]]
        }
        ids = track_ids(db, seed, ours)
        want = [anns[instance_token(name_of(seed), i)] for i in ids]
        np.testing.assert_array_equal(ours.gt_num_points, want)


def by_token(rows: list[dict]) -> dict[str, dict]:
    out = {r["token"]: r for r in rows}
    assert len(out) == len(rows), "duplicate tokens"
    return out


def walk(start: str, rows: dict[str, dict], step: str = "next") -> list[dict]:
    """The records from ``start`` along ``step`` (``next`` or ``prev``) to the chain's end."""
    out, cur = [], start
    while cur:
        out.append(rows[cur])
        cur = rows[cur][step]
        assert len(out) <= len(rows), "cycle"
    return out


def check_chain(chain: list[dict], rows: dict[str, dict], dt: int | None = None) -> None:
    """prev/next agree along ``chain``, time increases (by ``dt`` microseconds when given)."""
    assert chain[0]["prev"] == "" and chain[-1]["next"] == ""
    for a, b in itertools.pairwise(chain):
        assert a["next"] == b["token"] and b["prev"] == a["token"]
    ts = np.array([r["timestamp"] for r in chain])
    assert (np.diff(ts) > 0).all()
    if dt is not None:
        assert (np.diff(ts) == dt).all()
    back = walk(chain[-1]["token"], rows, "prev")
    assert [r["token"] for r in back[::-1]] == [r["token"] for r in chain]


def test_scene_and_sample_chains(tables):
    samples = by_token(tables["sample"])
    assert [s["name"] for s in tables["scene"]] == [name_of(s) for s in SEEDS]
    seen = 0
    for scene in tables["scene"]:
        chain = walk(scene["first_sample_token"], samples)
        assert chain[-1]["token"] == scene["last_sample_token"]
        assert len(chain) == scene["nbr_samples"] >= CFG.frames_per_scene
        assert all(s["scene_token"] == scene["token"] for s in chain)
        check_chain(chain, samples, round(KEYFRAME_DT * 1e6))
        seen += len(chain)
    assert seen == len(samples)


def test_sample_data_chain_and_keyframes(tables, root):
    sds, samples = by_token(tables["sample_data"]), by_token(tables["sample"])
    poses, calib = by_token(tables["ego_pose"]), by_token(tables["calibrated_sensor"])
    keyframes = [r for r in sds.values() if r["is_key_frame"]]
    assert sorted(r["sample_token"] for r in keyframes) == sorted(samples)  # one per sample
    firsts = [r for r in sds.values() if r["prev"] == ""]
    assert len(firsts) == len(SEEDS)
    seen = 0
    for first in firsts:
        chain = walk(first["token"], sds)
        check_chain(chain, sds, STEP_US)
        seen += len(chain)
        for r in chain:
            s = samples[r["sample_token"]]
            prev_t = samples[s["prev"]]["timestamp"] if s["prev"] else -1
            assert prev_t < r["timestamp"] <= s["timestamp"]  # a sweep belongs to the next sample
            assert (r["timestamp"] == s["timestamp"]) == r["is_key_frame"]
            assert poses[r["ego_pose_token"]]["timestamp"] == r["timestamp"]
            assert r["calibrated_sensor_token"] in calib
            assert r["filename"].startswith("samples/" if r["is_key_frame"] else "sweeps/")
            assert (root / r["filename"]).stat().st_size % 20 == 0
    assert seen == len(sds)
    blobs = list((root / "samples").rglob("*.pcd.bin")) + list((root / "sweeps").rglob("*.bin"))
    assert len(blobs) == len(sds)


def test_annotation_chains_and_keys(tables):
    anns, samples = by_token(tables["sample_annotation"]), by_token(tables["sample"])
    cats, attrs = by_token(tables["category"]), by_token(tables["attribute"])
    vis = by_token(tables["visibility"])
    assert [c["name"] for c in cats.values()] == ["human.pedestrian.adult"]
    seen = 0
    for inst in tables["instance"]:
        assert inst["category_token"] in cats
        chain = walk(inst["first_annotation_token"], anns)
        assert chain[-1]["token"] == inst["last_annotation_token"]
        assert len(chain) == inst["nbr_annotations"]
        assert all(a["instance_token"] == inst["token"] for a in chain)
        t = [samples[a["sample_token"]]["timestamp"] for a in chain]
        assert (np.diff(t) > 0).all()
        seen += len(chain)
        for a in chain:
            assert a["visibility_token"] in vis and all(x in attrs for x in a["attribute_tokens"])
            assert len(a["rotation"]) == 4 and abs(np.linalg.norm(a["rotation"]) - 1) < 1e-12
    assert seen == len(anns)
    logs = {r["token"] for r in tables["log"]}
    assert set(tables["map"][0]["log_tokens"]) == logs
    assert {s["log_token"] for s in tables["scene"]} == logs


def test_size_is_width_length_height(tmp_path: Path):
    """SimTown's pedestrians are round, so the round trip above cannot tell length from width:
    here lengths are stretched before writing. The reader must return them as length, and the
    stored counts must be those of the stretched, yawed boxes."""
    sc = simtown_scene(CFG, SEEDS[0])
    sc.size[:, 0] *= 2.5
    write_database(tmp_path, [sc])
    db = NuScenesDB(tmp_path, DEFAULT_VERSION)
    ann = next(a for anns in db.pedestrians.values() for a in anns)
    assert ann["size"][1] > 2 * ann["size"][0]  # w, l, h
    ref = simulate_scene(CFG, SEEDS[0])
    for f, ours in enumerate(scene_frames(db, name_of(SEEDS[0]), CFG.grid, **READ)[: len(ref)]):
        a, b = np.argsort(track_ids(db, SEEDS[0], ours)), np.argsort(ref[f].extras["track_id"])
        np.testing.assert_allclose(ours.gt_boxes[a, 3], 2.5 * ref[f].gt_boxes[b, 3], rtol=1e-6)
        np.testing.assert_allclose(ours.gt_boxes[a, 4], ref[f].gt_boxes[b, 4], rtol=1e-6)
    pairs = brute_force_counts(db)
    np.testing.assert_array_equal([a["num_lidar_pts"] for a, _ in pairs], [n for _, n in pairs])


def test_cli_writes_a_database_and_refuses_to_overwrite(tmp_path: Path, capsys):
    def run() -> int:
        return main(["--out", str(tmp_path), "--scenes", "1", "--frames", "1", "--first-seed", "5"])

    assert run() == 0
    assert "wrote 1 scenes" in capsys.readouterr().out
    db = NuScenesDB(tmp_path, DEFAULT_VERSION)
    assert list(db.scenes) == ["scene-0005"]
    assert run() == 2
    assert "already exists" in capsys.readouterr().err
