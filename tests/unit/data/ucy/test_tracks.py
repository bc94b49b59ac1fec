"""ETH/UCY reader and replay: counts on the packaged files, row errors, futures = file positions."""

from __future__ import annotations

import numpy as np
import pytest
from tests.helpers.paths import UCY

from pedpnp.core.geometry import world_to_ego
from pedpnp.data.simtown import SimConfig
from pedpnp.data.ucy.tracks import dense_tracks, read_tracks, replay_scene, scene_t0s

ZARA1 = UCY / "crowds_zara01.txt"

CFG = SimConfig(
    x_min=-12.8, x_max=12.8, y_min=-12.8, y_max=12.8, resolution=0.4, num_sweeps=2,
    sweep_dt=0.4, horizon=4.8, dt=0.4, frames_per_scene=2, frame_stride=4.0,
    num_parked_cars=4, beams=16, azimuth_steps=360, ego_speed=(0.0, 0.5),
)  # fmt: skip


def test_reader_counts_on_zara01():
    rows = read_tracks(ZARA1)
    assert rows.shape == (5153, 4)
    pos, valid, pids = dense_tracks(rows)
    assert pids.size == 148 and valid.any(0).all()
    fids = np.unique(rows[:, 0])
    assert fids.size == 872 and np.diff(fids).min() == 10
    # a regular 0.4 s grid from the first to the last frame id; 872 of its steps are annotated
    assert pos.shape[0] == (fids[-1] - fids[0]) / 10 + 1 and valid.any(1).sum() == 872
    assert valid.sum() == 5153


def test_malformed_row_names_file_and_line(tmp_path):
    bad = tmp_path / "bad.txt"
    bad.write_text("0\t1\t1.0\t2.0\n10\t1\t1.1\t2.1\n20\t1\tx\t2.2\n")
    with pytest.raises(ValueError, match=r"bad\.txt:3"):
        read_tracks(bad)
    short = tmp_path / "short.txt"
    short.write_text("0 1 1.0 2.0\n\n10 1 1.1\n")
    with pytest.raises(ValueError, match=r"short\.txt:3.*4 fields"):
        read_tracks(short)


def test_futures_are_the_files_positions_in_the_ego_frame():
    rows = read_tracks(ZARA1)
    pos, valid, pids = dense_tracks(rows)
    t0s = scene_t0s(pos.shape[0], CFG, 0.4, history=8)
    assert t0s.shape[1] == 2 and t0s.min() >= 7 and t0s.max() <= pos.shape[0] - 13
    frames = replay_scene(pos, valid, pids, t0s[3], CFG, 0.4, seed=0)
    fids = np.unique(rows[:, 0])
    checked = 0
    for fr in frames:
        fr.validate()
        assert fr.map.shape[0] > 0 and not fr.map.any()  # empty map
        e0 = np.array(fr.meta["ego_pose_world"])
        s0 = fr.meta["t0_step"]
        assert fr.gt_future.shape[1] == 12
        for i, pid in enumerate(fr.extras["track_id"]):
            for j in range(12):
                fid = fids[0] + (s0 + 1 + j) * (fids[1] - fids[0])
                hit = rows[(rows[:, 0] == fid) & (rows[:, 1] == pid)]
                assert bool(fr.gt_future_valid[i, j]) == (len(hit) == 1)
                if len(hit):
                    want = world_to_ego(hit[0, 2:4], e0)
                    np.testing.assert_allclose(fr.gt_future[i, j], want, atol=1e-4)
                    checked += 1
        assert (fr.gt_num_points >= 0).all()
    assert checked > 50
    # somebody is seen by the sensor, and the replay is deterministic
    assert sum(int((f.gt_num_points >= 10).sum()) for f in frames) > 0
    again = replay_scene(pos, valid, pids, t0s[3], CFG, 0.4, seed=0)
    assert all(np.array_equal(a.points, b.points) for a, b in zip(frames, again, strict=True))


def test_no_label_reads_a_future_annotation():
    """Moving every annotation after t0 changes the futures and no other label: boxes (the
    heading label included) and velocities are the same. (The scene's layout, ego pose and parked
    cars, is placed from the whole scene window, futures included: not covered here.)"""
    from pedpnp.data.ucy.tracks import _Replay, _track_labels, _velocity

    rng = np.random.default_rng(0)
    steps, n, s0 = 30, 12, 10
    pos = np.cumsum(rng.normal(0.0, 0.5, (steps, n, 2)), 0)  # random walks near the origin
    valid = np.ones((steps, n), dtype=bool)
    moved = pos.copy()
    moved[s0 + 1 :] += rng.normal(0.0, 2.0, moved[s0 + 1 :].shape)
    e0 = np.array([0.5, -0.3, 0.7])
    out = []
    for p in (pos, moved):
        rp = _Replay(p, valid, np.arange(n), CFG, 0.4, 1.0, 12, None, np.zeros((0, 6)), {})
        lab, boxes, fut, _ = _track_labels(rp, s0, e0)
        out.append((lab, boxes, fut, _velocity(rp, s0, lab, e0)))
    (lab_a, boxes_a, fut_a, vel_a), (lab_b, boxes_b, fut_b, vel_b) = out
    assert lab_a.size > 5
    np.testing.assert_array_equal(lab_a, lab_b)
    np.testing.assert_array_equal(boxes_a, boxes_b)
    np.testing.assert_array_equal(vel_a, vel_b)
    assert not np.array_equal(fut_a, fut_b)  # the futures did move


def test_the_heading_label_is_the_backward_difference():
    rows = read_tracks(ZARA1)
    pos, valid, pids = dense_tracks(rows)
    t0 = scene_t0s(pos.shape[0], CFG, 0.4, history=8)[3][:1]
    (frame,) = replay_scene(pos, valid, pids, t0, CFG, 0.4, seed=0)
    e0 = np.array(frame.meta["ego_pose_world"])
    s0 = frame.meta["t0_step"]
    column = {int(p): c for c, p in enumerate(pids)}
    checked = 0
    for i, pid in enumerate(frame.extras["track_id"]):
        c = column[int(pid)]
        d = pos[s0, c] - pos[s0 - 1, c]
        if valid[s0 - 1, c] and np.hypot(*d) > 0.05:
            want = np.arctan2(d[1], d[0]) - e0[2]
            assert abs(np.angle(np.exp(1j * (frame.gt_boxes[i, 2] - want)))) < 1e-4
            checked += 1
    assert checked > 5
