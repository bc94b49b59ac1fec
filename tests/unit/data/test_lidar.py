"""The ray caster against hand-computed geometry."""

from __future__ import annotations

import numpy as np
import pytest

from pedpnp.data.lidar import (
    BOX,
    CYLINDER,
    GROUND,
    MISS,
    LidarSpec,
    box_distance,
    cast_rays,
    cylinder_distance,
    ray_directions,
    render_sweep,
)

CLEAN = LidarSpec(range_noise=0.0, dropout=0.0)
NO_BOXES = np.zeros((0, 6))
NO_CYL = np.zeros((0, 4))


def _sweep(spec, boxes, cyl, seed=0):
    return render_sweep(spec, np.zeros(3), boxes, cyl, np.random.default_rng(seed))


def test_pedestrian_behind_parked_car_is_invisible():
    # two identical 1.2 m pedestrians 7.5 m away; a 1.5 m car stands between the sensor and one
    peds = np.array([[0.0, 7.5, 0.3, 1.2], [0.0, -7.5, 0.3, 1.2]])
    car = np.array([[0.0, -5.5, 0.0, 4.5, 1.8, 1.5]])
    _, counts = _sweep(CLEAN, car, peds)
    assert counts[0] > 20
    assert counts[1] == 0
    # without the car the second one is seen like the first
    _, counts_open = _sweep(CLEAN, NO_BOXES, peds)
    assert counts_open[1] > 20


def test_adult_behind_van_is_invisible_but_seen_in_the_open():
    peds = np.array([[10.0, 0.0, 0.3, 1.8], [-10.0, 0.0, 0.3, 1.8]])
    van = np.array([[-7.0, 0.0, np.pi / 2, 5.0, 2.0, 2.6]])
    _, counts = _sweep(CLEAN, van, peds)
    assert counts[0] > 20 and counts[1] == 0


def test_ground_hits_at_z0_and_at_the_beam_range():
    spec = LidarSpec(
        beams=8,
        fov_up=-5.0,
        fov_down=-25.0,
        azimuth_steps=90,
        range_noise=0.0,
        dropout=0.0,
        max_range=100.0,
    )
    dirs = ray_directions(spec)
    t, kind, _ = cast_rays(np.array([0.0, 0.0, 1.8]), dirs, NO_BOXES, NO_CYL)
    assert (kind == GROUND).all()
    pts = np.array([0.0, 0.0, 1.8]) + dirs * t[:, None]
    np.testing.assert_allclose(pts[:, 2], 0.0, atol=1e-9)
    elev = np.deg2rad(np.repeat(np.linspace(-25, -5, 8), 90))
    np.testing.assert_allclose(np.hypot(pts[:, 0], pts[:, 1]), 1.8 / np.tan(-elev), rtol=1e-9)
    # with noise: still at the ground within a few noise sigmas
    noisy, _ = _sweep(LidarSpec(range_noise=0.02, dropout=0.0), NO_BOXES, NO_CYL)
    assert np.abs(noisy[:, 2]).max() < 0.1 and np.abs(noisy[:, 2]).max() > 0.0


def test_upward_rays_miss_and_range_limit():
    spec = LidarSpec(
        beams=2, fov_up=10.0, fov_down=1.0, azimuth_steps=36, range_noise=0.0, dropout=0.0
    )
    pts, _ = _sweep(spec, NO_BOXES, NO_CYL)
    assert pts.shape == (0, 3)
    # the wall at 70 m is beyond max_range = 60 m
    far_wall = np.array([[70.5, 0.0, 0.0, 1.0, 400.0, 50.0]])
    pts, _ = _sweep(spec, far_wall, NO_CYL)
    assert pts.shape == (0, 3)


def test_range_to_wall_matches_geometry():
    wall = np.array([[10.5, 0.0, 0.0, 1.0, 40.0, 10.0]])  # face at x = 10
    origin = np.array([0.0, 0.0, 1.8])
    dirs = ray_directions(CLEAN)
    t, kind, _ = cast_rays(origin, dirs, wall, NO_CYL)
    az = np.arctan2(dirs[:, 1], dirs[:, 0])
    sel = (np.abs(az) < np.deg2rad(30)) & (kind == BOX)
    assert sel.sum() > 500
    horiz = np.hypot(dirs[sel, 0], dirs[sel, 1])
    np.testing.assert_allclose(t[sel], 10.0 / (horiz * np.cos(az[sel])), rtol=1e-9)
    pts = origin + dirs[sel] * t[sel, None]
    np.testing.assert_allclose(pts[:, 0], 10.0, atol=1e-9)
    # a ray straight at the wall, horizontal: exactly 10 m
    np.testing.assert_allclose(box_distance(origin, np.array([1.0, 0, 0]), wall[0]), 10.0)
    # rays behind the sensor never hit the wall
    assert not np.any(kind[np.abs(az) > np.deg2rad(100)] == BOX)


def test_oriented_box_and_cylinder_distances():
    origin = np.array([0.0, 0.0, 1.0])
    # a box rotated by 90 deg: its length now lies along y, so its x half-extent is width / 2
    box = np.array([5.0, 0.0, np.pi / 2, 4.0, 1.0, 2.0])
    np.testing.assert_allclose(box_distance(origin, np.array([1.0, 0, 0]), box), 4.5)
    assert np.isinf(box_distance(origin, np.array([0.0, 1.0, 0]), box))
    cyl = np.array([5.0, 0.0, 0.3, 1.7])
    np.testing.assert_allclose(cylinder_distance(origin, np.array([1.0, 0, 0]), cyl), 4.7)
    # top cap: a ray from above straight down onto the head
    down = cylinder_distance(np.array([5.0, 0.0, 3.0]), np.array([0.0, 0, -1.0]), cyl)
    np.testing.assert_allclose(down, 3.0 - 1.7)
    # passing above the head misses
    assert np.isinf(cylinder_distance(np.array([0.0, 0, 2.0]), np.array([1.0, 0, 0]), cyl))


def test_angular_culling_equals_brute_force():
    rng = np.random.default_rng(3)
    boxes = np.concatenate(
        [
            rng.uniform(-30, 30, (25, 2)),
            rng.uniform(-np.pi, np.pi, (25, 1)),
            rng.uniform(0.5, 20, (25, 2)),
            rng.uniform(0.5, 10, (25, 1)),
        ],
        1,
    )
    boxes = boxes[np.hypot(boxes[:, 0], boxes[:, 1]) > 12]  # keep the sensor outside every box
    cyl = np.concatenate(
        [
            rng.uniform(-15, 15, (40, 2)),
            rng.uniform(0.2, 0.4, (40, 1)),
            rng.uniform(1.2, 2.0, (40, 1)),
        ],
        1,
    )
    cyl = cyl[np.hypot(cyl[:, 0], cyl[:, 1]) > 1.0]
    origin = np.array([0.3, -0.2, 1.8])
    dirs = ray_directions(LidarSpec(beams=16, azimuth_steps=360), heading=0.3, phase=0.001)
    t, kind, obj = cast_rays(origin, dirs, boxes, cyl)
    tb = box_distance(origin, dirs[:, None], boxes[None]).min(1)
    tc = cylinder_distance(origin, dirs[:, None], cyl[None]).min(1)
    tg = np.where(dirs[:, 2] < 0, -1.8 / np.minimum(dirs[:, 2], -1e-12), np.inf)
    ref = np.minimum(np.minimum(tb, tc), tg)
    np.testing.assert_allclose(t, ref)
    assert (kind == BOX).sum() > 100 and (kind == CYLINDER).sum() > 50
    assert ((kind == MISS) == np.isinf(ref)).all()
    cyl_hit = kind == CYLINDER
    np.testing.assert_allclose(
        cylinder_distance(origin, dirs[cyl_hit], cyl[obj[cyl_hit]]), t[cyl_hit]
    )


@pytest.mark.parametrize("dropout", [0.0, 0.3])
def test_dropout_and_noise_statistics(dropout):
    spec = LidarSpec(beams=16, fov_up=-5.0, azimuth_steps=360, range_noise=0.05, dropout=dropout)
    pts, _ = _sweep(spec, NO_BOXES, NO_CYL, seed=1)
    assert abs(pts.shape[0] / (16 * 360) - (1 - dropout)) < 0.03
    # noise along the ray shows up as z-scatter around the ground of |dz| = sigma * sin(elev)
    assert 0.005 < pts[:, 2].std() < 0.05
