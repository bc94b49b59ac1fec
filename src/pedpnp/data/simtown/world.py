"""SimTown's static world (v2): a main street along world x crossed by a side street, and its map.

World frame: x along the main street, y to the left, z up, main street centred on ``y = 0``.

* Main street, from the centre out on each side: a driving lane of ``lane_width`` (the centre line
  sits on ``y = 0``), a parking lane of ``parking_width`` (its outer edge is the kerb, ``|y| = curb``),
  a sidewalk of ``sidewalk_width`` (to ``|y| = outer``), then a row of buildings with gaps (alleys).
* Cross street along y at ``x = cross_x``: one lane each way of ``cross_lane`` (kerb at
  ``|x - cross_x| = cross_curb``), sidewalks of the same width, buildings beyond. The intersection
  box is ``|x - cross_x| < cross_curb, |y| < curb``; the four corner squares are where sidewalks meet.
* Crosswalks ``(K, 5)`` rows ``cx, cy, half_x, half_y, group``: four at the intersection, each as wide
  as the sidewalk and joining two corner squares, and optionally one mid-block across the main
  street. ``group`` names the pedestrian signal: :data:`G_MAIN` (across the main street; walk while
  the cross street has green), :data:`G_CROSS` (across the cross street; walk while the main street
  has green), :data:`G_MID` (a mid-block push-button signal) or :data:`G_ZEBRA` (unsignalled).
* Driveways: kerb cuts across the sidewalk (and a gap in the parking lane) into an alley between
  buildings, ``(D, 4)`` rectangles ``cx, cy, half_x, half_y``.
* Parked cars (oriented boxes) stand in the parking lanes with gaps, never on a crosswalk, driveway
  or at the intersection.

Signals (:class:`Signals`): a two-phase cycle at the intersection (main-street green, 2 s all-red,
cross-street green, 2 s all-red) with a random offset per scene; pedestrians get "walk" during the
parallel car green except its last ``dont_walk`` seconds. The mid-block signal gives pedestrians
``mid_walk`` seconds of walk per ``mid_cycle`` and holds main-street cars on red during it plus 1 s.

Boxes everywhere are ``(B, 6)`` rows ``cx, cy, heading, length, width, height``, standing on ``z = 0``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pedpnp.core.geometry import BEVGrid, ego_to_world

#: Map raster channels, in order (recorded in every frame's ``meta["map_channels"]``).
MAP_CHANNELS = (
    "road",
    "driving_lane",
    "lane_divider",
    "lane_boundary",
    "stop_line",
    "parking",
    "driveway",
    "sidewalk",
    "crosswalk",
    "intersection",
    "signal_green",
    "signal_red",
    "building",
)

G_MAIN, G_CROSS, G_MID, G_ZEBRA = 0, 1, 2, 3
#: Half-width of painted lines (centre line, lane boundary, stop line) in metres.
LINE_HALF_WIDTH = 0.1
#: Mid-block crosswalk width along the road (m) and parked-car size ranges (m).
CROSSWALK_WIDTH = 4.0
DRIVEWAY_WIDTH = 3.0
CAR_LENGTH = (4.2, 4.8)
CAR_WIDTH = (1.75, 1.9)
CAR_HEIGHT = (1.4, 1.65)
#: Distance (m) of a stop line before the crosswalk it protects.
STOP_LINE_GAP = 1.0


@dataclass
class Signals:
    """Signal timing (seconds). ``t`` is scene time; phases repeat every :attr:`cycle`."""

    green_main: float
    green_cross: float
    offset: float
    mid_cycle: float
    mid_walk: float
    mid_offset: float
    clear: float = 2.0
    dont_walk: float = 3.0

    @property
    def cycle(self) -> float:
        return self.green_main + self.green_cross + 2 * self.clear

    def _phase(self, t: float) -> float:
        return (t + self.offset) % self.cycle

    def car_green(self, t: float) -> tuple[bool, bool]:
        """``(main street green, cross street green)`` at ``t``."""
        p = self._phase(t)
        b0 = self.green_main + self.clear
        return p < self.green_main, b0 <= p < b0 + self.green_cross

    def mid_walk_now(self, t: float) -> bool:
        return (t + self.mid_offset) % self.mid_cycle < self.mid_walk

    def mid_car_red(self, t: float) -> bool:
        """Main-street cars held at the mid-block signal (walk phase plus 1 s clearance)."""
        return (t + self.mid_offset) % self.mid_cycle < self.mid_walk + 1.0

    def ped_green(self, groups: np.ndarray, t: float) -> np.ndarray:
        """``(K,)`` bool: "walk" shown for crosswalks of ``groups (K,)`` (zebra: always True)."""
        p = self._phase(t)
        b0 = self.green_main + self.clear
        walk_cross = p < self.green_main - self.dont_walk
        walk_main = b0 <= p < b0 + self.green_cross - self.dont_walk
        g = np.asarray(groups)
        out = np.where(g == G_MAIN, walk_main, walk_cross)
        out = np.where(g == G_MID, self.mid_walk_now(t), out)
        return np.where(g == G_ZEBRA, True, out).astype(bool)


@dataclass
class World:
    """The static geometry of one scene (world frame; see the module docstring)."""

    x_lo: float
    x_hi: float
    y_lim: float
    lane_width: float
    parking_width: float
    sidewalk_width: float
    cross_x: float
    cross_lane: float
    crosswalks: np.ndarray  # (K, 5) cx, cy, half_x, half_y, group
    driveways: np.ndarray  # (D, 4) cx, cy, half_x, half_y
    buildings: np.ndarray  # (B, 6)
    cars: np.ndarray  # (C, 6) parked cars
    signals: Signals

    @property
    def curb(self) -> float:
        """``|y|`` of the main street's kerb (outer edge of the parking lane)."""
        return self.lane_width + self.parking_width

    @property
    def outer(self) -> float:
        """``|y|`` of the main street's building line (outer edge of the sidewalk)."""
        return self.curb + self.sidewalk_width

    @property
    def cross_curb(self) -> float:
        """``|x - cross_x|`` of the cross street's kerb."""
        return self.cross_lane

    @property
    def cross_outer(self) -> float:
        return self.cross_curb + self.sidewalk_width

    @property
    def boxes(self) -> np.ndarray:
        """All static solid boxes, buildings then parked cars: ``(B + C, 6)``."""
        return np.concatenate([self.buildings, self.cars], 0)

    def crosswalk_at(self, xy: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Index ``(...,)`` of the crosswalk holding each point ``(..., 2)`` (shrunk by ``margin``),
        else -1."""
        cw = self.crosswalks
        d = np.abs(np.asarray(xy)[..., None, :] - cw[:, :2])
        inside = (d[..., 0] < cw[:, 2] - margin) & (d[..., 1] < cw[:, 3] - margin)
        return np.where(inside.any(-1), inside.argmax(-1), -1)

    def on_road(self, xy: np.ndarray) -> np.ndarray:
        """``(...,)`` bool: the point lies on asphalt (main street, cross street or intersection)."""
        x, y = np.asarray(xy)[..., 0], np.asarray(xy)[..., 1]
        return (np.abs(y) < self.curb) | (np.abs(x - self.cross_x) < self.cross_curb)


def _row_of_boxes(
    rng: np.random.Generator,
    lo: float,
    hi: float,
    lengths: tuple[float, float],
    gaps: tuple[float, float],
) -> tuple[np.ndarray, np.ndarray]:
    """Start and length of consecutive intervals along ``[lo, hi]`` separated by random gaps."""
    n = int((hi - lo) / (lengths[0] + gaps[0])) + 2
    ln = rng.uniform(*lengths, n)
    gp = rng.uniform(*gaps, n)
    start = lo - rng.uniform(0, lengths[1]) + np.concatenate([[0.0], np.cumsum(ln + gp)[:-1]])
    keep = (start < hi) & (start + ln > lo)
    return start[keep], ln[keep]


def _cut(start: np.ndarray, ln: np.ndarray, holes: list[tuple[float, float]]):
    """Intervals ``[start, start + ln)`` with the ``holes`` removed (pieces under 2 m dropped)."""
    a, b = start.copy(), start + ln
    for h0, h1 in holes:
        left_a, left_b = a, np.minimum(b, h0)
        right_a, right_b = np.maximum(a, h1), b
        a = np.concatenate([left_a, right_a])
        b = np.concatenate([left_b, right_b])
        keep = b - a >= 2.0
        a, b = a[keep], b[keep]
    order = np.argsort(a, kind="stable")
    return a[order], (b - a)[order]


@dataclass
class _Street:
    """Widths drawn for one scene and the cross street's position ``xi`` (see :class:`World`)."""

    lane: float
    park: float
    side: float
    cross_lane: float
    xi: float = 0.0

    @property
    def curb(self) -> float:
        return self.lane + self.park

    @property
    def outer(self) -> float:
        return self.curb + self.side

    @property
    def cxo(self) -> float:
        """``|x - xi|`` of the cross street's building line."""
        return self.cross_lane + self.side


def _crosswalks(
    rng: np.random.Generator, st: _Street, cw_range: tuple[float, float], keep_clear: float | None
) -> tuple[np.ndarray, bool]:
    """Crosswalks ``(K, 5)``: E/W across the main street, N/S across the cross street (each joins
    two corners), and with probability 0.5 a mid-block one (whether it was placed is returned)."""
    xi, side, curb, cxo = st.xi, st.side, st.curb, st.cxo
    cws = [[xi + s * (st.cross_lane + side / 2), 0.0, side / 2, curb, G_MAIN] for s in (-1.0, 1.0)]
    cws += [[xi, s * (curb + side / 2), st.cross_lane, side / 2, G_CROSS] for s in (-1.0, 1.0)]
    mid_ok = False
    if rng.random() < 0.5:
        # a mid-block crosswalk at least 12 m from the intersection corridor, inside the range
        cands = rng.uniform(cw_range[0], cw_range[1], 8)
        far = np.abs(cands - xi) > cxo + CROSSWALK_WIDTH / 2 + 12.0
        if keep_clear is not None:
            far &= np.abs(cands - keep_clear) > CROSSWALK_WIDTH / 2 + 4.0
        if far.any():
            xm = float(cands[np.argmax(far)])
            grp = G_MID if rng.random() < 0.6 else G_ZEBRA
            cws.append([xm, 0.0, CROSSWALK_WIDTH / 2, curb, grp])
            mid_ok = True
    return np.array(cws, np.float64), mid_ok


def _driveways(
    rng: np.random.Generator, st: _Street, crosswalks: np.ndarray, c_range: tuple[float, float]
) -> tuple[np.ndarray, dict[float, list[tuple[float, float]]]]:
    """Driveways ``(D, 4)``, up to 2 per side away from crosswalks and the intersection, and the
    x intervals per side (``-1.0``, ``1.0``) that buildings must leave open."""
    corridor = (st.xi - st.cxo - 1.0, st.xi + st.cxo + 1.0)
    ways, holes = [], {-1.0: [corridor], 1.0: [corridor]}
    for s in (-1.0, 1.0):
        for x in rng.uniform(c_range[0], c_range[1], 2):
            clear = np.abs(x - crosswalks[:, 0]) > crosswalks[:, 2] + DRIVEWAY_WIDTH
            if clear.all() and not corridor[0] - 3 < x < corridor[1] + 3:
                ways.append([x, s * (st.curb + st.side / 2), DRIVEWAY_WIDTH / 2, st.side / 2])
                holes[s].append((x - DRIVEWAY_WIDTH / 2 - 0.5, x + DRIVEWAY_WIDTH / 2 + 0.5))
    return np.array(ways, np.float64).reshape(-1, 4), holes


def _buildings(
    rng: np.random.Generator,
    st: _Street,
    x_lo: float,
    x_hi: float,
    y_lim: float,
    holes: dict[float, list[tuple[float, float]]],
) -> np.ndarray:
    """Building rows ``(B, 6)`` along both sides of the main street (leaving ``holes`` open) and
    along the cross street, on both of its sides and both halves (y > 0 and y < 0)."""
    outer = st.outer
    buildings = []
    for s in (-1.0, 1.0):
        start, ln = _row_of_boxes(rng, x_lo, x_hi, (8.0, 25.0), (0.0, 5.0))
        start, ln = _cut(start, ln, sorted(holes[s]))
        depth = rng.uniform(8.0, 14.0, start.size)
        height = rng.uniform(6.0, 20.0, start.size)
        cy = s * (outer + depth / 2)
        buildings.append(np.stack([start + ln / 2, cy, 0 * ln, ln, depth, height], -1))
        # along the cross street, on side s of it (x side), both halves (y > 0 and y < 0)
        for sy in (-1.0, 1.0):
            start, ln = _row_of_boxes(rng, outer, y_lim, (8.0, 20.0), (0.0, 4.0))
            end = np.minimum(start + ln, y_lim)
            start = np.maximum(start, outer)
            ok = end - start >= 2.0
            start, ln = start[ok], (end - start)[ok]
            depth = rng.uniform(8.0, 14.0, start.size)
            height = rng.uniform(6.0, 20.0, start.size)
            cyy = sy * (start + ln / 2)
            cxx = st.xi + s * (st.cxo + depth / 2)
            buildings.append(np.stack([cxx, cyy, 0 * ln + np.pi / 2, ln, depth, height], -1))
    return np.concatenate(buildings, 0)


def _parked_cars(
    rng: np.random.Generator,
    st: _Street,
    crosswalks: np.ndarray,
    driveways: np.ndarray,
    c_range: tuple[float, float],
    num: int,
) -> np.ndarray:
    """Parked cars ``(C, 6)``: candidate slots along each parking lane, then a random subset (gaps
    emerge), none at the intersection, a mid-block crosswalk or a driveway."""
    c_lo, c_hi = c_range
    slot = 6.5
    n_slots = max(int((c_hi - c_lo) / slot), 1)
    sx = c_lo + (np.arange(n_slots) + 0.5) * slot
    sx = np.concatenate([sx, sx])
    sy = np.repeat([-1.0, 1.0], n_slots) * (st.lane + st.park / 2)
    ok = np.abs(sx - st.xi) > st.cxo + 4.0
    mid = crosswalks[4:, 0]
    if mid.size:
        ok &= np.abs(sx[:, None] - mid[None]).min(1) > CROSSWALK_WIDTH / 2 + 3.5
    if driveways.size:
        same = np.sign(sy)[:, None] == np.sign(driveways[None, :, 1])
        near = np.abs(sx[:, None] - driveways[None, :, 0]) < DRIVEWAY_WIDTH / 2 + 3.0
        ok &= ~(same & near).any(1)
    idx = np.flatnonzero(ok)
    idx = rng.permutation(idx)[: min(num, idx.size)]
    idx.sort()
    c = idx.size
    return np.stack(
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


def _signals(rng: np.random.Generator, mid_ok: bool) -> Signals:
    """Random signal timings (the mid-block ones drawn only if that crosswalk exists)."""
    return Signals(
        green_main=float(rng.uniform(9.0, 14.0)),
        green_cross=float(rng.uniform(7.0, 11.0)),
        offset=float(rng.uniform(0.0, 40.0)),
        mid_cycle=float(rng.uniform(16.0, 24.0)) if mid_ok else 20.0,
        mid_walk=float(rng.uniform(5.0, 8.0)) if mid_ok else 6.0,
        mid_offset=float(rng.uniform(0.0, 24.0)) if mid_ok else 0.0,
    )


def make_world(
    rng: np.random.Generator,
    x_lo: float,
    x_hi: float,
    num_parked_cars: int,
    crosswalk_range: tuple[float, float] | None = None,
    cars_range: tuple[float, float] | None = None,
    y_lim: float = 80.0,
    keep_clear: float | None = None,
) -> World:
    """A random town section over ``x in [x_lo, x_hi]``, ``|y| <= y_lim``.

    The intersection (and the mid-block crosswalk, with probability 0.5) are placed in
    ``crosswalk_range`` and parked cars in ``cars_range`` (default: the whole street), so the caller
    can put them where the sensor will be; neither comes within 4 m of ``x = keep_clear`` (where
    the ego stands at the start). Deterministic given ``rng``.
    """
    st = _Street(
        lane=float(rng.uniform(3.0, 3.75)),
        park=float(rng.uniform(2.0, 2.5)),
        side=float(rng.uniform(2.5, 4.5)),
        cross_lane=float(rng.uniform(3.0, 3.5)),
    )
    cw_range = crosswalk_range or (x_lo, x_hi)
    xi = float(rng.uniform(*cw_range))
    if keep_clear is not None and abs(xi - keep_clear) < st.cxo + 4.0:
        xi = keep_clear + np.sign(xi - keep_clear + 1e-9) * (st.cxo + 4.0 + rng.uniform(0.0, 6.0))
    st.xi = xi
    crosswalks, mid_ok = _crosswalks(rng, st, cw_range, keep_clear)
    c_range = cars_range or (x_lo, x_hi)
    driveways, holes = _driveways(rng, st, crosswalks, c_range)
    buildings = _buildings(rng, st, x_lo, x_hi, y_lim, holes)
    cars = _parked_cars(rng, st, crosswalks, driveways, c_range, num_parked_cars)
    return World(
        x_lo=x_lo,
        x_hi=x_hi,
        y_lim=y_lim,
        lane_width=st.lane,
        parking_width=st.park,
        sidewalk_width=st.side,
        cross_x=xi,
        cross_lane=st.cross_lane,
        crosswalks=crosswalks,
        driveways=driveways,
        buildings=buildings,
        cars=cars,
        signals=_signals(rng, mid_ok),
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


def segment_hits_boxes(a: np.ndarray, b: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """``(N, B)`` bool: does the 2D segment from ``a (2,)`` to each ``b (N, 2)`` cross the footprint
    of each box ``(B, 6)`` (slab test in each box's frame; touching counts)."""
    n, k = b.shape[0], boxes.shape[0]
    if n == 0 or k == 0:
        return np.zeros((n, k), bool)
    c, s = np.cos(boxes[:, 2]), np.sin(boxes[:, 2])
    ox, oy = a[0] - boxes[:, 0], a[1] - boxes[:, 1]
    d = b - a  # (N, 2)
    lo_t = np.zeros((n, k))
    hi_t = np.ones((n, k))
    for o, dd, half in (
        (ox * c + oy * s, d[:, :1] * c + d[:, 1:] * s, boxes[:, 3] / 2),
        (-ox * s + oy * c, -d[:, :1] * s + d[:, 1:] * c, boxes[:, 4] / 2),
    ):
        dd = np.where(np.abs(dd) < 1e-12, 1e-12, dd)
        t1, t2 = (-half - o) / dd, (half - o) / dd
        lo_t = np.maximum(lo_t, np.minimum(t1, t2))
        hi_t = np.minimum(hi_t, np.maximum(t1, t2))
    return hi_t >= lo_t


def _boxes_on_cells(wxy: np.ndarray, boxes: np.ndarray, ego_pose: np.ndarray) -> np.ndarray:
    """:func:`points_in_boxes` for the cell centres ``wxy (H, W, 2)`` of a grid, with a fast path:
    when the ego heading is 0 (cell x depends on the column only, y on the row only), boxes at a
    multiple of 90 degrees are tested as a product of a row test and a column test."""
    if boxes.shape[0] == 0:
        return np.zeros(wxy.shape[:2], bool)
    quarter = np.abs(np.sin(2 * boxes[:, 2])) < 1e-9
    if ego_pose[2] != 0.0 or not quarter.any():
        return points_in_boxes(wxy, boxes)
    q = boxes[quarter]
    along_x = np.abs(np.cos(q[:, 2])) > 0.5
    hx = np.where(along_x, q[:, 3], q[:, 4]) / 2
    hy = np.where(along_x, q[:, 4], q[:, 3]) / 2
    xs, ys = wxy[0, :, 0], wxy[:, 0, 1]
    in_c = np.abs(xs[None, :] - q[:, 0:1]) <= hx[:, None]  # (B, W)
    in_r = np.abs(ys[None, :] - q[:, 1:2]) <= hy[:, None]  # (B, H)
    out = (in_r.astype(np.float32).T @ in_c.astype(np.float32)) > 0
    if (~quarter).any():
        out |= points_in_boxes(wxy, boxes[~quarter])
    return out


def _in_rects(x: np.ndarray, y: np.ndarray, rects: np.ndarray) -> np.ndarray:
    """``(K, ...)`` bool: point ``(x, y)`` inside each axis-aligned rect ``(K, >=4)`` cx cy hx hy."""
    r = rects.reshape(rects.shape[0], *([1] * x.ndim), rects.shape[-1])
    return (np.abs(x - r[..., 0]) < r[..., 2]) & (np.abs(y - r[..., 1]) < r[..., 3])


@dataclass
class _Cells:
    """World coordinates of a grid's cell centres and the street masks every channel builds on."""

    x: np.ndarray  # (H, W) world x
    y: np.ndarray  # (H, W) world y
    ax: np.ndarray  # |x - cross_x|
    ay: np.ndarray  # |y|
    in_x: np.ndarray  # inside the world's x range
    in_y: np.ndarray  # inside its |y| range
    half: float  # half-width of a painted line, grown by a cell's half extent
    main: np.ndarray  # main street asphalt
    cross: np.ndarray  # cross street asphalt


def _cells(world: World, grid: BEVGrid, wxy: np.ndarray, ego_pose: np.ndarray) -> _Cells:
    """:class:`_Cells` for cell centres ``wxy (H, W, 2)`` in the world."""
    x, y = wxy[..., 0], wxy[..., 1]
    ay, ax = np.abs(y), np.abs(x - world.cross_x)
    in_x = (x >= world.x_lo) & (x <= world.x_hi)
    in_y = ay <= world.y_lim
    half = LINE_HALF_WIDTH + grid.resolution / 2 * (
        abs(np.cos(ego_pose[2])) + abs(np.sin(ego_pose[2]))
    )
    main = in_x & (ay < world.curb)
    cross = in_y & (ax < world.cross_curb)
    return _Cells(x, y, ax, ay, in_x, in_y, half, main, cross)


def _stop_lines(world: World, cl: _Cells, lane: np.ndarray) -> np.ndarray:
    """Stop lines: ``STOP_LINE_GAP`` before each crosswalk, across the approaching lane
    (right-hand traffic: +x at y < 0, -x at y > 0, +y at x > cross_x, -y at x < cross_x)."""
    x, y, half = cl.x, cl.y, cl.half
    stop = np.zeros_like(cl.main)
    for c in world.crosswalks:
        if c[4] == G_CROSS:
            ys = c[1] + np.sign(c[1]) * (c[3] + STOP_LINE_GAP)
            appr = np.sign(c[1]) * (x - world.cross_x) < 0
            stop |= cl.cross & (np.abs(y - ys) < half) & appr
            continue
        at_inter = c[4] == G_MAIN
        for s in (-1.0, 1.0):  # s = -1: stop on the -x side for +x traffic (y < 0)
            if at_inter and np.sign(c[0] - world.cross_x) != s:
                continue
            xs = c[0] + s * (c[2] + STOP_LINE_GAP)
            appr = (y > 0) if s > 0 else (y < 0)
            stop |= lane & cl.main & (np.abs(x - xs) < half) & appr
    return stop


def _driveway_masks(world: World, cl: _Cells) -> tuple[np.ndarray, np.ndarray]:
    """``(driveway rectangles, their kerb cuts through the parking lane)`` as ``(H, W)`` masks."""
    if not world.driveways.size:
        empty = np.zeros_like(cl.main)
        return empty, empty
    dw = world.driveways
    cut = np.stack(
        [
            dw[:, 0],
            np.sign(dw[:, 1]) * (world.lane_width + world.parking_width / 2),
            dw[:, 2],
            np.full(len(dw), world.parking_width / 2),
        ],
        -1,
    )
    return _in_rects(cl.x, cl.y, dw).any(0), _in_rects(cl.x, cl.y, cut).any(0)


def _building_mask(
    world: World, grid: BEVGrid, wxy: np.ndarray, ego_pose: np.ndarray
) -> np.ndarray:
    """``(H, W)``: cells inside a building footprint (only buildings that can reach the grid)."""
    b = world.buildings
    reach = np.hypot(grid.x_max - grid.x_min, grid.y_max - grid.y_min) + np.hypot(b[:, 3], b[:, 4])
    centre = ego_to_world(
        np.array([(grid.x_min + grid.x_max) / 2, (grid.y_min + grid.y_max) / 2]), ego_pose
    )
    near = np.hypot(b[:, 0] - centre[0], b[:, 1] - centre[1]) < reach / 2
    return _boxes_on_cells(wxy, b[near], ego_pose)


def rasterize_map(world: World, grid: BEVGrid, ego_pose: np.ndarray, t: float = 0.0) -> np.ndarray:
    """The map raster ``(M, H, W)`` uint8 of :data:`MAP_CHANNELS` on ``grid`` in the ego frame, with
    the pedestrian signals as shown at scene time ``t``.

    Each cell is classified by its centre (``BEVGrid.cell_centres``) mapped into the world. Areas
    follow the centre rule; painted lines (centre lines, lane boundaries, stop lines), thinner than a
    cell, mark every cell whose square they overlap (exact for roads along the ego axes,
    conservative otherwise), so they never vanish. ``signal_green`` / ``signal_red`` are the
    crosswalk cells of signalled crosswalks showing walk / don't walk (zebras are in neither).
    """
    ego_pose = np.asarray(ego_pose, np.float64)
    centres = grid.cell_centres().numpy().astype(np.float64)  # (H, W, 2)
    wxy = ego_to_world(centres, ego_pose)
    cl = _cells(world, grid, wxy, ego_pose)
    ax, ay, in_x, in_y, half, main, cross = (
        cl.ax,
        cl.ay,
        cl.in_x,
        cl.in_y,
        cl.half,
        cl.main,
        cl.cross,
    )
    road = main | cross
    inter = main & cross
    cw_in = _in_rects(cl.x, cl.y, world.crosswalks)  # (K, H, W)
    cw = cw_in.any(0) & road
    lane = (main & (ay < world.lane_width)) | cross
    divider = ((in_x & (ay < half) & ~cross) | (in_y & (ax < half) & ~main)) & ~cw
    boundary = (in_x & (np.abs(ay - world.lane_width) < half) & ~cross) & ~cw
    stop = _stop_lines(world, cl, lane) & ~cw & ~inter
    drive, kerb_cut = _driveway_masks(world, cl)
    parking = main & (ay >= world.lane_width) & ~cw & ~cross & ~kerb_cut
    side_main = in_x & (ay >= world.curb) & (ay < world.outer) & ~cross
    side_cross = in_y & (ax >= world.cross_curb) & (ax < world.cross_outer) & ~main
    sidewalk = side_main | side_cross
    drive = drive & sidewalk
    building = _building_mask(world, grid, wxy, ego_pose) & ~road & ~sidewalk
    green_k = world.signals.ped_green(world.crosswalks[:, 4], t)
    signalled = world.crosswalks[:, 4] != G_ZEBRA
    sig_g = (cw_in & (green_k & signalled)[:, None, None]).any(0) & cw
    sig_r = (cw_in & (~green_k & signalled)[:, None, None]).any(0) & cw
    channels = [road, lane, divider, boundary, stop, parking, drive, sidewalk, cw, inter]
    return np.stack([*channels, sig_g, sig_r, building], 0).astype(np.uint8)
