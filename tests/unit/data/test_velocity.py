"""``gt_velocity``: SimTown and UCY frames carry the labelled velocity at t0, it round-trips through
the scene cache (old files load as None), and it is collated into batches."""

from __future__ import annotations

import numpy as np
import torch
from tests.helpers.paths import UCY

from pedpnp.data.cache import load_scene, save_scene
from pedpnp.data.simtown import SimConfig, simulate_scene
from pedpnp.data.types import Frame, collate
from pedpnp.data.ucy.tracks import dense_tracks, read_tracks, replay_scene, scene_t0s

SIM = SimConfig(
    x_min=-12.0, x_max=12.0, y_min=-12.0, y_max=12.0, resolution=0.5, num_sweeps=3,
    horizon=2.0, dt=0.5, frames_per_scene=3, frame_stride=0.5, num_pedestrians=25, beams=16,
    azimuth_steps=360,
)  # fmt: skip
UCY_CFG = SimConfig(
    x_min=-12.8, x_max=12.8, y_min=-12.8, y_max=12.8, resolution=0.4, num_sweeps=2,
    sweep_dt=0.4, horizon=4.8, dt=0.4, frames_per_scene=2, frame_stride=4.0,
    num_parked_cars=4, beams=16, azimuth_steps=360, ego_speed=(0.0, 0.5),
)  # fmt: skip


def _straight(frame, dt: float, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """Velocity and ``(future[0] - position) / dt`` of the pedestrians whose first two future
    steps continue their first one within ``tol`` m (straight, steady walkers)."""
    pos, fut, ok = frame.gt_boxes[:, :2], frame.gt_future, frame.gt_future_valid
    first = fut[:, 0] - pos
    second = fut[:, 1] - fut[:, 0]
    keep = ok[:, :2].all(1) & (np.linalg.norm(second - first, axis=1) < tol)
    return frame.gt_velocity[keep], first[keep] / dt


def test_simtown_velocity_matches_the_first_future_step_of_straight_walkers():
    frames = simulate_scene(SIM, 7)
    vs, fds = [], []
    for f in frames:
        assert f.gt_velocity is not None and f.gt_velocity.shape == (f.gt_boxes.shape[0], 2)
        assert np.isfinite(f.gt_velocity).all()  # every t0 has a simulated step before it
        v, fd = _straight(f, SIM.dt, tol=0.02)
        vs.append(v)
        fds.append(fd)
    v, fd = np.concatenate(vs), np.concatenate(fds)
    moving = np.linalg.norm(fd, axis=1) > 0.3
    assert moving.sum() >= 5
    np.testing.assert_allclose(v[moving], fd[moving], atol=0.1)


def test_ucy_velocity_is_the_previous_annotation_in_the_ego_frame():
    pos, valid, pids = dense_tracks(read_tracks(UCY / "crowds_zara01.txt"))
    t0s = scene_t0s(pos.shape[0], UCY_CFG, 0.4, history=8)
    frames = replay_scene(pos, valid, pids, t0s[3], UCY_CFG, 0.4, seed=0)
    vs, fds = [], []
    for f in frames:
        assert f.gt_velocity is not None and f.gt_velocity.shape == (f.gt_boxes.shape[0], 2)
        finite = np.isfinite(f.gt_velocity).all(1)
        assert finite.mean() > 0.8  # NaN only where the track is not annotated 0.4 s earlier
        v, fd = _straight(f, 0.4, tol=0.05)
        vs.append(v)
        fds.append(fd)
    v, fd = np.concatenate(vs), np.concatenate(fds)
    ok = np.isfinite(v).all(1) & (np.linalg.norm(fd, axis=1) > 0.3)
    assert ok.sum() >= 3
    # real annotations: a backward and a forward difference of a steady walker agree to ~0.1 m/s
    err = np.abs(v[ok] - fd[ok])
    assert np.median(err) < 0.1 and err.max() < 0.35


def test_velocity_round_trips_and_old_files_load_none(tmp_path):
    frames = simulate_scene(SIM, 3)
    frames[0].gt_velocity[0] = np.nan  # no past
    save_scene(frames, tmp_path / "new.npz")
    back = load_scene(tmp_path / "new.npz")
    for a, b in zip(frames, back, strict=True):
        np.testing.assert_array_equal(a.gt_velocity, b.gt_velocity)
    for f in frames:
        f.gt_velocity = None  # a file written before the field existed
    save_scene(frames, tmp_path / "old.npz")
    assert all(f.gt_velocity is None for f in load_scene(tmp_path / "old.npz"))


def _frame(n: int, velocity: torch.Tensor | None) -> Frame:
    return Frame(
        lidar=torch.zeros(1, 2, 2), map=torch.zeros(1, 2, 2), gt_boxes=torch.zeros(n, 5),
        gt_future=torch.zeros(n, 2, 2), gt_future_valid=torch.ones(n, 2, dtype=torch.bool),
        gt_num_points=torch.ones(n, dtype=torch.long), occupancy=torch.zeros(2, 1, 1),
        gt_velocity=velocity,
    )  # fmt: skip


def test_collate_fills_frames_without_velocity_with_nan():
    batch = collate([_frame(2, torch.ones(2, 2)), _frame(1, None)])
    assert batch.gt_velocity is not None and batch.gt_velocity.shape == (3, 2)
    assert torch.isnan(batch.gt_velocity[2]).all() and (batch.gt_velocity[:2] == 1).all()
    assert collate([_frame(1, None)]).gt_velocity is None
