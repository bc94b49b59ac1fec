"""The town and its map raster: channels where the geometry says, in the t0 ego frame."""

from __future__ import annotations

import numpy as np
import pytest

from pedpnp.core.geometry import BEVGrid
from pedpnp.data.simtown.world import (
    G_CROSS,
    G_MAIN,
    MAP_CHANNELS,
    make_world,
    points_in_boxes,
    rasterize_map,
    segment_hits_boxes,
)

GRID = BEVGrid(-20.0, 20.0, -20.0, 20.0, 0.25)
CH = {name: i for i, name in enumerate(MAP_CHANNELS)}


@pytest.fixture(params=[0, 1, 2])
def world(request):
    return make_world(
        np.random.default_rng(request.param), -80.0, 120.0, 12, (-15.0, 35.0), (-30.0, 50.0)
    )


def _at(raster, grid, xy_ego):
    r, c = grid.pixel_index(np.asarray(xy_ego, np.float64))
    return raster[:, r, c]


def test_shape_dtype_binary_and_exclusive_areas(world):
    m = rasterize_map(world, GRID, np.array([world.cross_x, -world.lane_width / 2, 0.0]))
    assert m.shape == (len(MAP_CHANNELS), 160, 160) and m.dtype == np.uint8
    assert set(np.unique(m)) <= {0, 1}
    for name in ("road", "sidewalk", "building", "crosswalk", "intersection", "stop_line"):
        assert m[CH[name]].any(), name
    assert (m[CH["road"]].astype(int) + m[CH["sidewalk"]] + m[CH["building"]]).max() == 1
    # signals only on crosswalks, never both colours
    sig = m[CH["signal_green"]].astype(int) + m[CH["signal_red"]]
    assert sig.max() <= 1 and not (sig & (1 - m[CH["crosswalk"]])).any()


def test_channels_where_geometry_says(world):
    xi = world.cross_x
    ego = np.array([xi, -world.lane_width / 2, 0.0])  # ego at the intersection's x
    m = rasterize_map(world, GRID, ego)
    ey = world.lane_width / 2  # ego-frame y of the main street's centre line
    assert _at(m, GRID, [0.1, 0.1])[CH["intersection"]] == 1
    # corner squares are sidewalk; the cross street beyond the crosswalks is road, not intersection
    c = world.cross_curb + world.sidewalk_width / 2
    for sx in (-1, 1):
        for sy in (-1, 1):
            cell = _at(m, GRID, [sx * c, sy * (world.curb + world.sidewalk_width / 2) + ey])
            assert cell[CH["sidewalk"]] == 1 and cell[CH["road"]] == 0
    far = _at(m, GRID, [0.3, world.outer + 3.0 + ey])
    assert far[CH["road"]] == 1 and far[CH["intersection"]] == 0 and far[CH["crosswalk"]] == 0
    # crosswalks across the main street join the corners
    for sx in (-1, 1):
        cell = _at(m, GRID, [sx * c, ey])
        assert cell[CH["crosswalk"]] == 1 and cell[CH["road"]] == 1
    # a building row beyond the main sidewalk, away from the cross street
    b = world.buildings
    bx, by = b[:, 0] - xi, b[:, 1] + ey
    inside = (np.abs(bx) < 18) & (np.abs(by) < 18) & (b[:, 3] > 2)
    assert inside.any()
    j = np.flatnonzero(inside)[0]
    assert _at(m, GRID, [bx[j], by[j]])[CH["building"]] == 1


def test_signal_channels_follow_the_phase(world):
    xi = world.cross_x
    ego = np.array([xi, 0.0, 0.0])
    sig = world.signals
    ts = np.arange(0.0, sig.cycle, 1.0)
    seen = set()
    for t in ts:
        m = rasterize_map(world, GRID, ego, t=float(t))
        green = sig.ped_green(world.crosswalks[:, 4], float(t))
        for k, cw in enumerate(world.crosswalks[:4]):
            cell = _at(m, GRID, [cw[0] - xi, cw[1]])
            assert cell[CH["signal_green"]] == int(green[k])
            assert cell[CH["signal_red"]] == int(not green[k])
            seen.add((int(cw[4]), bool(green[k])))
        main_g, cross_g = sig.car_green(float(t))
        # pedestrians never walk across a street whose cars have green
        assert not (main_g and green[world.crosswalks[:, 4] == G_MAIN].any())
        assert not (cross_g and green[world.crosswalks[:, 4] == G_CROSS].any())
    assert seen == {(G_MAIN, True), (G_MAIN, False), (G_CROSS, True), (G_CROSS, False)}


def test_rotated_ego_frame(world):
    # ego heading +90 deg: the main street runs along the ego y axis, world -y is ego +x
    m = rasterize_map(world, GRID, np.array([world.cross_x + 15.0, 0.0, np.pi / 2]))
    assert _at(m, GRID, [0.0, 2.0])[CH["road"]] == 1
    assert _at(m, GRID, [world.curb + 0.3, 2.0])[CH["sidewalk"]] == 1
    assert m[CH["road"]][:, 80].mean() > 0.9  # row index grows with ego y: a vertical band


def test_parked_cars_in_parking_lanes_off_crosswalks_and_intersection(world):
    c = world.cars
    assert 0 < len(c) <= 12
    np.testing.assert_array_less(world.lane_width, np.abs(c[:, 1]))
    np.testing.assert_array_less(np.abs(c[:, 1]), world.curb)
    assert (world.crosswalk_at(c[:, :2]) < 0).all()
    assert (np.abs(c[:, 0] - world.cross_x) > world.cross_outer).all()
    xs = np.sort(c[c[:, 1] < 0, 0])
    assert (np.diff(xs) > 4.8).all()
    assert points_in_boxes(c[:, :2], c).all()


def test_segment_hits_boxes_by_hand():
    box = np.array([[5.0, 0.0, 0.0, 2.0, 2.0, 1.5]])
    ends = np.array([[10.0, 0.0], [10.0, 5.0], [3.0, 0.0], [5.0, 0.5], [10.0, 1.9]])
    hit = segment_hits_boxes(np.zeros(2), ends, box)[:, 0]
    # through it, beside it, short of it, ending inside, grazing the corner region (y=0.76..0.95)
    assert hit.tolist() == [True, False, False, True, True]
    rot = np.array([[5.0, 0.0, np.pi / 4, 4.0, 0.2, 1.0]])
    assert segment_hits_boxes(np.zeros(2), np.array([[10.0, 0.0]]), rot)[0, 0]
    assert not segment_hits_boxes(np.zeros(2), np.array([[10.0, 3.5]]), rot)[0, 0]
