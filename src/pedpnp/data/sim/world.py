"""SimTown's static world: one straight street along the world x axis, and its map raster.

World frame: x along the road, y to the left, z up, road centred on ``y = 0``. Across the street,
from the centre out on each side: a driving lane of ``lane_width`` (the lane divider sits on
``y = 0``), a parking lane of ``parking_width`` (its outer edge is the curb), a sidewalk of
``sidewalk_width``, then a row of buildings (axis-aligned boxes with gaps, i.e. alleys). One or two
crosswalks cross the whole carriageway (lanes and parking lanes) at random x; parked cars (oriented
boxes) stand in the parking lanes with gaps, never on a crosswalk.

Boxes everywhere are ``(B, 6)`` rows ``cx, cy, heading, length, width, height``, standing on
``z = 0``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pedpnp.geometry import BEVGrid

MAP_CHANNELS = ("road", "lane_divider", "sidewalk", "crosswalk", "parking", "building")

#: Half-width of the painted lane divider (m).
DIVIDER_HALF_WIDTH = 0.1
#: Crosswalk width along the road (m) and parked-car size ranges (m).
CROSSWALK_WIDTH = 4.0
CAR_LENGTH = (4.2, 4.8)
CAR_WIDTH = (1.75, 1.9)
CAR_HEIGHT = (1.4, 1.65)


@dataclass
class World:
    """The static geometry of one scene (world frame; see the module docstring)."""

    x_lo: float
    x_hi: float
    lane_width: float
    parking_width: float
    sidewalk_width: float
    crosswalks: np.ndarray  # (K,) crosswalk centre x; each spans CROSSWALK_WIDTH along x
    buildings: np.ndarray  # (B, 6)
    cars: np.ndarray  # (C, 6)

    @property
    def curb(self) -> float:
        """``|y|`` of the curb (outer edge of the parking lane)."""
        return self.lane_width + self.parking_width

    @property
    def outer(self) -> float:
        """``|y|`` of the building line (outer edge of the sidewalk)."""
        return self.curb + self.sidewalk_width

    @property
    def boxes(self) -> np.ndarray:
        """All solid boxes, buildings then cars: ``(B + C, 6)``."""
        return np.concatenate([self.buildings, self.cars], 0)

    def on_crosswalk_x(self, x: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Index of the crosswalk whose x-span (shrunk by ``margin``) holds each ``x``, else -1."""
        if self.crosswalks.size == 0:
            return np.full(np.shape(x), -1, np.int64)
        d = np.abs(np.asarray(x)[..., None] - self.crosswalks)
        inside = d < CROSSWALK_WIDTH / 2 - margin
        return np.where(inside.any(-1), inside.argmax(-1), -1)


def _row_of_boxes(
    rng: np.random.Generator,
    x_lo: float,
    x_hi: float,
    lengths: tuple[float, float],
    gaps: tuple[float, float],
) -> tuple[np.ndarray, np.ndarray]:
    """Start and length of consecutive intervals along ``[x_lo, x_hi]`` separated by random gaps."""
    n = int((x_hi - x_lo) / (lengths[0] + gaps[0])) + 2
    ln = rng.uniform(*lengths, n)
    gp = rng.uniform(*gaps, n)
    start = x_lo - rng.uniform(0, lengths[1]) + np.concatenate([[0.0], np.cumsum(ln + gp)[:-1]])
    keep = (start < x_hi) & (start + ln > x_lo)
    return start[keep], ln[keep]


def make_world(
    rng: np.random.Generator,
    x_lo: float,
    x_hi: float,
    num_parked_cars: int,
    crosswalk_range: tuple[float, float] | None = None,
    cars_range: tuple[float, float] | None = None,
) -> World:
    """A random street over ``[x_lo, x_hi]``.

    Crosswalks are placed in ``crosswalk_range`` and parked cars in ``cars_range`` (default: the
    whole street), so the caller can put them where the sensor will be. Deterministic given ``rng``.
    """
    lane = float(rng.uniform(3.0, 3.75))
    park = float(rng.uniform(2.0, 2.5))
    side = float(rng.uniform(2.5, 4.5))
    outer = lane + park + side
    cw_lo, cw_hi = crosswalk_range or (x_lo, x_hi)
    k = int(rng.integers(1, 3))
    if k == 2 and cw_hi - cw_lo > 3 * CROSSWALK_WIDTH:
        a = rng.uniform(cw_lo, cw_hi - 2 * CROSSWALK_WIDTH)
        b = rng.uniform(a + 2 * CROSSWALK_WIDTH, cw_hi)
        crosswalks = np.array([a, b])
    else:
        crosswalks = np.array([rng.uniform(cw_lo, cw_hi)])

    buildings = []
    for s in (-1.0, 1.0):
        start, ln = _row_of_boxes(rng, x_lo, x_hi, (8.0, 25.0), (0.0, 5.0))
        depth = rng.uniform(8.0, 14.0, start.size)
        height = rng.uniform(6.0, 20.0, start.size)
        cy = s * (outer + depth / 2)
        buildings.append(np.stack([start + ln / 2, cy, 0 * ln, ln, depth, height], -1))

    # Parked cars: candidate slots along each parking lane, then a random subset (gaps emerge).
    slot = 6.5
    c_lo, c_hi = cars_range or (x_lo, x_hi)
    n_slots = max(int((c_hi - c_lo) / slot), 1)
    sx = c_lo + (np.arange(n_slots) + 0.5) * slot
    sx = np.concatenate([sx, sx])
    sy = np.repeat([-1.0, 1.0], n_slots) * (lane + park / 2)
    ok = np.abs(sx[:, None] - crosswalks[None]).min(1) > CROSSWALK_WIDTH / 2 + 3.5
    idx = np.flatnonzero(ok)
    idx = rng.permutation(idx)[: min(num_parked_cars, idx.size)]
    idx.sort()
    c = idx.size
    cars = np.stack(
        [
            sx[idx] + rng.uniform(-0.7, 0.7, c),
            sy[idx] + rng.uniform(-0.15, 0.15, c),
            rng.choice([0.0, np.pi], c) + rng.normal(0, 0.03, c),
            rng.uniform(*CAR_LENGTH, c),
            rng.uniform(*CAR_WIDTH, c),
            rng.uniform(*CAR_HEIGHT, c),
        ],
        -1,
    ).reshape(c, 6)
    return World(
        x_lo=x_lo,
        x_hi=x_hi,
        lane_width=lane,
        parking_width=park,
        sidewalk_width=side,
        crosswalks=crosswalks,
        buildings=np.concatenate(buildings, 0),
        cars=cars,
    )


def points_in_boxes(xy: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """``(...,)`` bool: does each point ``(..., 2)`` lie in the footprint of any box ``(B, 6)``."""
    if boxes.shape[0] == 0:
        return np.zeros(xy.shape[:-1], bool)
    flat = xy.reshape(-1, 1, 2) - boxes[None, :, :2]
    c, s = np.cos(boxes[:, 2]), np.sin(boxes[:, 2])
    lx = flat[..., 0] * c + flat[..., 1] * s
    ly = -flat[..., 0] * s + flat[..., 1] * c
    inside = (np.abs(lx) <= boxes[:, 3] / 2) & (np.abs(ly) <= boxes[:, 4] / 2)
    return inside.any(-1).reshape(xy.shape[:-1])


def ego_to_world(xy: np.ndarray, ego_pose: np.ndarray) -> np.ndarray:
    """Points ``(..., 2)`` in the frame of the pose ``(x, y, heading)`` to world coordinates."""
    c, s = np.cos(ego_pose[2]), np.sin(ego_pose[2])
    x = xy[..., 0] * c - xy[..., 1] * s + ego_pose[0]
    y = xy[..., 0] * s + xy[..., 1] * c + ego_pose[1]
    return np.stack([x, y], -1)


def world_to_ego(xy: np.ndarray, ego_pose: np.ndarray) -> np.ndarray:
    """World points ``(..., 2)`` into the frame of the pose ``(x, y, heading)``."""
    c, s = np.cos(ego_pose[2]), np.sin(ego_pose[2])
    dx, dy = xy[..., 0] - ego_pose[0], xy[..., 1] - ego_pose[1]
    return np.stack([dx * c + dy * s, -dx * s + dy * c], -1)


def rasterize_map(world: World, grid: BEVGrid, ego_pose: np.ndarray) -> np.ndarray:
    """The map raster ``(M, H, W)`` uint8 of :data:`MAP_CHANNELS` on ``grid`` in the ego frame.

    Each cell is classified by its centre (``BEVGrid.cell_centres``) mapped into the world. Areas
    follow the centre rule; the lane divider, thinner than a cell, marks every cell whose square it
    overlaps (exact for a road along the ego x axis, conservative otherwise), so it never vanishes.
    """
    centres = grid.cell_centres().numpy().astype(np.float64)  # (H, W, 2)
    wxy = ego_to_world(centres, np.asarray(ego_pose, np.float64))
    x, ay = wxy[..., 0], np.abs(wxy[..., 1])
    in_x = (x >= world.x_lo) & (x <= world.x_hi)
    road = in_x & (ay < world.curb)
    half_cell = grid.resolution / 2 * (abs(np.cos(ego_pose[2])) + abs(np.sin(ego_pose[2])))
    divider = in_x & (ay < DIVIDER_HALF_WIDTH + half_cell)
    sidewalk = in_x & (ay >= world.curb) & (ay < world.outer)
    cw = road & (world.on_crosswalk_x(x) >= 0)
    divider &= ~cw
    parking = road & (ay >= world.lane_width) & ~cw
    b = world.buildings
    reach = np.hypot(grid.x_max - grid.x_min, grid.y_max - grid.y_min) + np.hypot(b[:, 3], b[:, 4])
    centre = ego_to_world(
        np.array([(grid.x_min + grid.x_max) / 2, (grid.y_min + grid.y_max) / 2]), ego_pose
    )
    near = np.hypot(b[:, 0] - centre[0], b[:, 1] - centre[1]) < reach / 2
    building = in_x & points_in_boxes(wxy, b[near])
    out = np.stack([road, divider, sidewalk, cw, parking, building], 0)
    return out.astype(np.uint8)
