"""The street and its map raster: channels where the geometry says, in the t0 ego frame."""

from __future__ import annotations

import numpy as np
import pytest

from pedpnp.data.sim.world import (
    CROSSWALK_WIDTH,
    MAP_CHANNELS,
    make_world,
    points_in_boxes,
    rasterize_map,
)
from pedpnp.geometry import BEVGrid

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


def test_shape_dtype_and_binary(world):
    m = rasterize_map(world, GRID, np.array([0.0, -world.lane_width / 2, 0.0]))
    assert m.shape == (len(MAP_CHANNELS), 160, 160) and m.dtype == np.uint8
    assert set(np.unique(m)) <= {0, 1}
    assert m[CH["road"]].any() and m[CH["sidewalk"]].any() and m[CH["building"]].any()
    # road, sidewalk and building never overlap
    assert (m[CH["road"]].astype(int) + m[CH["sidewalk"]] + m[CH["building"]]).max() == 1


def test_channels_where_geometry_says(world):
    ego_x = 7.3
    ego = np.array([ego_x, -world.lane_width / 2, 0.0])
    m = rasterize_map(world, GRID, ego)
    ey = world.lane_width / 2  # ego-frame y of the world road centre line
    under = _at(m, GRID, [0.1, 0.1])
    assert under[CH["road"]] == 1 and under[CH["building"]] == 0 and under[CH["sidewalk"]] == 0
    assert (
        _at(m, GRID, [0.0, ey + 0.01])[CH["lane_divider"]] == 1 or world.on_crosswalk_x(ego_x) >= 0
    )
    # the divider is one line: no divider a lane away
    assert _at(m, GRID, [0.0, ey + world.lane_width / 2])[CH["lane_divider"]] == 0
    # sidewalk centre on both sides
    for s in (-1, 1):
        y_world = s * (world.curb + world.sidewalk_width / 2)
        cell = _at(m, GRID, [0.0, y_world + world.lane_width / 2])
        assert cell[CH["sidewalk"]] == 1 and cell[CH["road"]] == 0
    # parking lane, away from crosswalks
    xs = np.arange(-19.0, 19.0, 0.5)
    free = world.on_crosswalk_x(xs + ego_x, margin=-0.5) < 0
    x_free = xs[free][0]
    y_park = -(world.lane_width + world.parking_width / 2)
    cell = _at(m, GRID, [x_free, y_park + world.lane_width / 2])
    assert cell[CH["parking"]] == 1 and cell[CH["road"]] == 1
    # a building centre inside the grid is a building cell
    b = world.buildings
    bx, by = b[:, 0] - ego_x, b[:, 1] + world.lane_width / 2
    inside = (np.abs(bx) < 18) & (np.abs(by) < 18) & (b[:, 3] > 2)
    if inside.any():
        j = np.flatnonzero(inside)[0]
        assert _at(m, GRID, [bx[j], by[j]])[CH["building"]] == 1
    # far to the side (>= building line): building or an alley, never road
    far = _at(m, GRID, [0.0, -(world.outer + 1.0) + world.lane_width / 2])
    assert far[CH["road"]] == 0 and far[CH["sidewalk"]] == 0


def test_crosswalk_channel_spans_the_road(world):
    cx = world.crosswalks[0]
    ego = np.array([cx - 5.0, -world.lane_width / 2, 0.0])
    m = rasterize_map(world, GRID, ego)
    for y_world in np.linspace(-world.curb + 0.2, world.curb - 0.2, 7):
        cell = _at(m, GRID, [5.0, y_world + world.lane_width / 2])
        assert cell[CH["crosswalk"]] == 1 and cell[CH["road"]] == 1 and cell[CH["parking"]] == 0
    x_off = 5.0 + CROSSWALK_WIDTH / 2 + 0.5
    off = _at(m, GRID, [x_off, 0.0])
    assert off[CH["crosswalk"]] == int(world.on_crosswalk_x(x_off + ego[0]) >= 0)
    assert off[CH["road"]] == 1


def test_rotated_ego_frame():
    world = make_world(np.random.default_rng(5), -80.0, 80.0, 0)
    # ego heading +90 deg: the road runs along the ego y axis and world -y is ego +x
    m = rasterize_map(world, GRID, np.array([0.0, 0.0, np.pi / 2]))
    assert _at(m, GRID, [0.0, 15.0])[CH["road"]] == 1
    assert _at(m, GRID, [world.curb + 0.3, 0.0])[CH["sidewalk"]] == 1
    assert _at(m, GRID, [world.curb + 0.3, 0.0])[CH["road"]] == 0
    # row index grows with ego y: the road is a vertical band of columns
    road = m[CH["road"]]
    assert road[:, 80].all()


def test_parked_cars_in_parking_lanes_off_crosswalks(world):
    c = world.cars
    assert c.shape == (12, 6)
    np.testing.assert_array_less(world.lane_width, np.abs(c[:, 1]))
    np.testing.assert_array_less(np.abs(c[:, 1]), world.curb)
    assert (world.on_crosswalk_x(c[:, 0], margin=-c[:, 3].max() / 2) < 0).all()
    # no two cars overlap: no car's centre inside another car's footprint, slot spacing > length
    xs = np.sort(c[c[:, 1] < 0, 0])
    assert (np.diff(xs) > 4.8).all()
    # a car's footprint holds its own centre
    own = np.stack([points_in_boxes(c[i : i + 1, :2], c[i : i + 1]) for i in range(len(c))])
    assert own.all()
    assert points_in_boxes(c[:, :2], c).all()
