"""SimTown scenes end to end: contract, determinism, ego-motion compensation, the file cache."""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import replace

import numpy as np
import pytest

from pedpnp.data.cache import save_scene
from pedpnp.data.simtown import MAP_CHANNELS, SimConfig, load_scene, simulate_scene, write_split
from pedpnp.data.simtown.agents import PedTracks
from pedpnp.data.simtown.generate import render_frames, sim_config_hash, timeline
from pedpnp.data.simtown.world import Signals, World

SMALL = dict(
    x_min=-12.0,
    x_max=12.0,
    y_min=-12.0,
    y_max=12.0,
    resolution=0.5,
    num_sweeps=3,
    horizon=2.0,
    dt=0.5,
    frames_per_scene=3,
    frame_stride=0.5,
    num_pedestrians=25,
    beams=16,
    azimuth_steps=360,
)


@pytest.fixture(scope="module")
def cfg():
    return SimConfig(**SMALL)


@pytest.fixture(scope="module")
def scene(cfg):
    return simulate_scene(cfg, 7)


def _sha(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_frame_fields_shapes_and_dtypes(cfg, scene):
    assert len(scene) == 3
    t = cfg.num_future
    for f, fr in enumerate(scene):
        n = fr.gt_boxes.shape[0]
        assert fr.points.dtype == np.float32 and fr.points.shape[1] == 4 and len(fr.points) > 1000
        assert fr.map.dtype == np.uint8 and fr.map.shape == (len(MAP_CHANNELS), 48, 48)
        assert fr.gt_boxes.dtype == np.float32 and fr.gt_boxes.shape == (n, 5)
        assert fr.gt_future.dtype == np.float32 and fr.gt_future.shape == (n, t, 2)
        assert fr.gt_future_valid.dtype == bool and fr.gt_future_valid.shape == (n, t)
        assert fr.gt_num_points.dtype == np.int32 and fr.gt_num_points.shape == (n,)
        assert n > 0
        assert set(np.unique(fr.points[:, 3])) == {0.0, 1.0, 2.0}
        assert cfg.grid.contains(fr.points[:, :2]).all()
        assert cfg.grid.contains(fr.gt_boxes[:, :2]).all()
        np.testing.assert_allclose(fr.gt_boxes[:, 3], fr.gt_boxes[:, 4])
        assert ((fr.gt_boxes[:, 3] > 0.45) & (fr.gt_boxes[:, 3] < 0.7)).all()
        assert np.abs(fr.gt_boxes[:, 2]).max() <= np.pi
        assert fr.meta["scene_id"] == 7 and fr.meta["dataset"] == "simtown"
        assert fr.meta["map_channels"] == list(MAP_CHANNELS)
        assert fr.meta["t0"] == pytest.approx(0.2 + 0.5 * f)
        fr.validate()


def test_labels_move_plausibly_and_match_points(cfg, scene):
    for fr in scene:
        step = np.linalg.norm(fr.gt_future[:, 0] - fr.gt_boxes[:, :2], axis=-1)
        ok = fr.gt_future_valid[:, 0]
        assert (step[ok] <= 1.8 * 1.4 * cfg.dt + 1e-3).all()
        # each pedestrian's t0 points lie on it: count sweep-0 points inside its cylinder
        p0 = fr.points[fr.points[:, 3] == 0]
        d = np.linalg.norm(p0[None, :, :2] - fr.gt_boxes[:, None, :2], axis=-1)
        near = d < fr.gt_boxes[:, None, 3] / 2 + 0.1  # range noise 0.02 m
        assert (near.sum(1) >= fr.gt_num_points).all()
        assert fr.gt_num_points.sum() > 0
    # walkers head where they go: heading vs displacement, for the moving ones
    fr = scene[0]
    disp = fr.gt_future[:, 0] - fr.gt_boxes[:, :2]
    moving = np.linalg.norm(disp, axis=-1) > 0.3
    ang = np.arctan2(disp[moving, 1], disp[moving, 0]) - fr.gt_boxes[moving, 2]
    assert np.median(np.abs((ang + np.pi) % (2 * np.pi) - np.pi)) < 0.5


def test_deterministic_per_seed(cfg, scene, tmp_path):
    again = simulate_scene(cfg, 7)
    other = simulate_scene(cfg, 8)
    for a, b in zip(scene, again, strict=True):
        for name in ("points", "map", "gt_boxes", "gt_future", "gt_future_valid", "gt_num_points"):
            assert getattr(a, name).tobytes() == getattr(b, name).tobytes(), name
        assert a.meta == b.meta
    assert scene[0].points.shape != other[0].points.shape or not np.array_equal(
        scene[0].points, other[0].points
    )
    save_scene(scene, tmp_path / "a.npz")
    save_scene(again, tmp_path / "b.npz")
    save_scene(other, tmp_path / "c.npz")
    assert _sha(tmp_path / "a.npz") == _sha(tmp_path / "b.npz") != _sha(tmp_path / "c.npz")


def _wall_world():
    wall = np.array([[30.5, 0.0, 0.0, 1.0, 60.0, 8.0]])  # face at world x = 30
    return World(
        x_lo=-100.0,
        x_hi=100.0,
        y_lim=100.0,
        lane_width=3.5,
        parking_width=2.0,
        sidewalk_width=3.0,
        cross_x=500.0,
        cross_lane=3.0,
        crosswalks=np.zeros((0, 5)),
        driveways=np.zeros((0, 4)),
        buildings=wall,
        cars=np.zeros((0, 6)),
        signals=Signals(10.0, 10.0, 0.0, 20.0, 6.0, 0.0),
    )


def test_ego_motion_compensation_puts_static_points_in_place():
    cfg = SimConfig(
        **{**SMALL, "x_max": 36.0, "x_min": -12.0, "num_sweeps": 5, "range_noise": 0.01}
    )
    tl = timeline(cfg)
    v = 8.0
    t = np.arange(tl.num_steps) * 0.1
    ego = np.stack([v * t, np.zeros_like(t), np.zeros_like(t)], -1)
    empty = np.zeros((tl.num_steps, 0))
    peds = PedTracks(
        np.zeros((tl.num_steps, 0, 2)),
        empty,
        empty.astype(bool),
        empty.astype(np.int8),
        np.zeros(0),
        np.zeros(0),
    )
    frames = render_frames(cfg, _wall_world(), peds, ego, np.random.default_rng(0))
    for f, fr in enumerate(frames):
        wall_x = 30.0 - ego[tl.t0[f], 0]
        high = fr.points[fr.points[:, 2] > 2.5]  # only the wall is that tall
        for k in range(cfg.num_sweeps):
            pk = high[high[:, 3] == k]
            assert len(pk) > 20
            # uncompensated, sweep k would sit v * k * 0.1 = 0.8 k m further away
            np.testing.assert_allclose(pk[:, 0], wall_x, atol=0.06)


def test_write_split_resume_manifest_and_workers(cfg, tmp_path):
    small = replace(cfg, frames_per_scene=2)
    folder = write_split(small, tmp_path, "train", [1, 2, 3], progress=False)
    assert folder == tmp_path / "train"
    files = {s: folder / f"scene_{s:06d}.npz" for s in (1, 2, 3)}
    sha = {s: _sha(p) for s, p in files.items()}
    mtime = {s: os.stat(p).st_mtime_ns for s, p in files.items()}
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["scene_count"] == 3 and manifest["frame_count"] == 6
    assert manifest["files"] == {p.name: sha[s] for s, p in files.items()}
    assert manifest["config"]["beams"] == 16 and manifest["config_hash"] == sim_config_hash(small)
    frames = [fr for p in files.values() for fr in load_scene(p)]
    assert manifest["pedestrian_count"] == sum(len(fr.gt_boxes) for fr in frames)

    files[2].unlink()
    write_split(small, tmp_path, "train", [1, 2, 3], progress=False)
    assert files[2].exists() and _sha(files[2]) == sha[2]
    assert os.stat(files[1]).st_mtime_ns == mtime[1] and os.stat(files[3]).st_mtime_ns == mtime[3]
    assert sorted(p.name for p in folder.iterdir()) == [
        "manifest.json",
        "scene_000001.npz",
        "scene_000002.npz",
        "scene_000003.npz",
    ]
    loaded = load_scene(files[1])
    direct = simulate_scene(small, 1)
    for a, b in zip(loaded, direct, strict=True):
        np.testing.assert_array_equal(a.points, b.points)
        np.testing.assert_array_equal(a.gt_future_valid, b.gt_future_valid)
        assert a.meta == b.meta

    # a process pool writes the same bytes
    par = write_split(small, tmp_path, "par", [2, 3], workers=2, progress=False)
    assert _sha(par / "scene_000002.npz") == sha[2] and _sha(par / "scene_000003.npz") == sha[3]


def test_corrupt_files_raise_naming_the_file(cfg, scene, tmp_path):
    good = tmp_path / "scene_000007.npz"
    save_scene(scene, good)
    data = good.read_bytes()
    bad = tmp_path / "truncated.npz"
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match=r"truncated\.npz"):
        load_scene(bad)
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip file at all")
    with pytest.raises(ValueError, match=r"junk\.npz"):
        load_scene(junk)
    other = tmp_path / "other.npz"
    np.savez(other, x=np.zeros(3))
    with pytest.raises(ValueError, match=r"other\.npz.*missing"):
        load_scene(other)
    with pytest.raises(ValueError, match=r"missing\.npz"):
        load_scene(tmp_path / "missing.npz")
    assert len(load_scene(good)) == len(scene)
