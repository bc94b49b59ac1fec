"""SimTown agents (v2): a rule-based, social-force crowd and lane-following cars, vectorised.

Pedestrians (one row per person; a Python loop over time steps only):

* Each has a preferred speed (0.8-1.8 m/s), a radius, a height, a lateral place on the sidewalk and a
  mode: ``WALK`` along a sidewalk (``axis`` 0: main street, moving in x; 1: cross street, moving in
  y), ``WAIT`` at a kerb, ``CROSS`` a street, ``STAND`` (idle; a share ``standing_prob`` stands all
  scene, walkers pause now and then for 2-8 s).
* Decision points make the futures multimodal. Entering a corner square of the intersection towards
  it, a walker goes straight (crosses the street ahead), turns onto the other street's sidewalk,
  crosses the other street (to the opposite corner) or pauses, with probabilities
  :data:`CORNER_CHOICES`. At a mid-block crosswalk a walker crosses with ``crossing_prob``.
* Signals: a crosser walks to the kerb and waits until its crosswalk shows walk and no moving car is
  within :data:`GAP_DISTANCE` (gap acceptance); zebras need only the gap. A share ``jaywalk_prob``
  are jaywalkers: they cross on red when the gap allows, and now and then cross mid-block outside
  any crosswalk. A crossing counts as jaywalking when it starts on red or outside a crosswalk.
* Groups: a share ``group_prob`` of people walk in groups of 2-3 that keep a formation around the
  leader (who makes every decision); followers are pulled to their slot beside the leader.
* Social force (Helbing-Molnar style): ``(v_desired - v) / tau`` plus exponential repulsion from
  other pedestrians, building walls and car bodies (parked, moving, ego); a step that would enter a
  building or a car footprint is not taken.
* Appearance / disappearance: pedestrians who leave the active region despawn; new ones appear at the
  region's sidewalk borders walking inwards (``spawn_rate`` per second, Poisson).

Cars (index 0 is the ego): one lane each way on both streets (right-hand traffic), no turns. Each
car drives towards its cruise speed and brakes (comfortable 2.5 m/s^2 target, up to 7 m/s^2) for the
nearest obstacle ahead in its corridor: a red stop line it can still stop at, a pedestrian, or
another car. Cars other than the ego wrap around at the end of their lane (far outside the sensor
range). Fixed step :data:`SIM_DT`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pedpnp.data.types import B_CROSSING, B_GROUP, B_JAYWALKING, B_STANDING, B_WAITING

from .world import G_CROSS, G_MID, STOP_LINE_GAP, Signals, World

SIM_DT = 0.1
WALK, CROSS, STAND, WAIT = 0, 1, 2, 3
#: Corner decision: straight across, turn onto the other street, cross the other street, pause.
CORNER_CHOICES = (0.35, 0.25, 0.3, 0.1)
#: Share of walkers that start mid-crossing on a crosswalk.
START_ON_CROSSWALK = 0.15
GAP_DISTANCE = 15.0
JAYWALK_HAZARD = 0.08  # mid-block jaywalks per second of walking, for a jaywalker
IDLE_HAZARD = 0.02  # pauses per second of walking
TAU = 0.4
PED_A, PED_B = 2.0, 0.3
WALL_A, WALL_B = 3.0, 0.2
CAR_A, CAR_B = 4.0, 0.3
EGO_LENGTH, EGO_WIDTH, EGO_HEIGHT = 4.6, 1.9, 1.5
CAR_ACCEL, CAR_COMFORT, CAR_BRAKE = 2.0, 2.5, 7.0


@dataclass
class PedTracks:
    """World-frame tracks of ``N`` pedestrians over ``S`` steps of :data:`SIM_DT`.

    ``xy (S, N, 2)``, ``heading (S, N)``, ``alive (S, N)`` bool, ``mode (S, N)`` int8,
    ``radius (N,)``, ``height (N,)``, ``behaviour (S, N)`` uint8 bits ``B_*``, ``leader (N,)`` index
    of each one's group leader (itself when alone). Positions freeze once a pedestrian despawns.
    """

    xy: np.ndarray
    heading: np.ndarray
    alive: np.ndarray
    mode: np.ndarray
    radius: np.ndarray
    height: np.ndarray
    behaviour: np.ndarray | None = None
    leader: np.ndarray | None = field(default=None)

    def __post_init__(self) -> None:
        if self.behaviour is None:
            self.behaviour = np.zeros(self.alive.shape, np.uint8)
        if self.leader is None:
            self.leader = np.arange(self.radius.shape[0])

    def cylinders(self, step: int) -> tuple[np.ndarray, np.ndarray]:
        """Cylinders ``(C, 4)`` ``x, y, radius, height`` of the pedestrians alive at ``step``, and
        their indices ``(C,)``."""
        idx = np.flatnonzero(self.alive[step])
        cyl = np.concatenate(
            [self.xy[step, idx], self.radius[idx, None], self.height[idx, None]], 1
        )
        return cyl, idx


@dataclass
class CrowdParams:
    """Behaviour knobs of :func:`simulate_agents` (shares in [0, 1], rates per second)."""

    num: int = 30
    crossing_prob: float = 0.5
    standing_prob: float = 0.1
    jaywalk_prob: float = 0.15
    group_prob: float = 0.3
    spawn_rate: float = 1.2
    num_cars: int = 6


def _box_push(pos: np.ndarray, boxes: np.ndarray, radius: np.ndarray, a: float, b: float):
    """Repulsion ``(N, 2)`` from box footprints ``(B, 6)`` and whether each point ``(N, 2)`` is
    within ``radius`` of any footprint ``(N,)``."""
    if boxes.shape[0] == 0:
        return np.zeros_like(pos), np.zeros(pos.shape[0], bool)
    c, s = np.cos(boxes[:, 2]), np.sin(boxes[:, 2])
    d = pos[:, None, :] - boxes[None, :, :2]
    lx = d[..., 0] * c + d[..., 1] * s
    ly = -d[..., 0] * s + d[..., 1] * c
    qx = np.clip(lx, -boxes[:, 3] / 2, boxes[:, 3] / 2)
    qy = np.clip(ly, -boxes[:, 4] / 2, boxes[:, 4] / 2)
    ex, ey = lx - qx, ly - qy  # from the nearest footprint point, in the box frame
    dist = np.hypot(ex, ey)
    inside = dist < 1e-9
    # inside: push out along the shallower axis
    px = np.where(np.abs(lx) / boxes[:, 3] > np.abs(ly) / boxes[:, 4], np.sign(lx), 0.0)
    ex = np.where(inside, px, ex / np.maximum(dist, 1e-9))
    ey = np.where(
        inside, np.where(px == 0, np.sign(ly) + (ly == 0), 0.0), ey / np.maximum(dist, 1e-9)
    )
    mag = a * np.exp((radius[:, None] - dist) / b) * (dist < 2.0)
    fx = (ex * c - ey * s) * mag
    fy = (ex * s + ey * c) * mag
    hit = (dist < radius[:, None]).any(1)
    return np.stack([fx.sum(1), fy.sum(1)], -1), hit


def _car_boxes(s_pos, lane_axis, lane_dir, lane_lat, length, width, height) -> np.ndarray:
    """World boxes ``(M, 6)`` of cars at lane coordinates ``s_pos`` (travel direction positive)."""
    coord = lane_dir * s_pos
    x = np.where(lane_axis == 0, coord, lane_lat)
    y = np.where(lane_axis == 0, lane_lat, coord)
    heading = np.where(lane_axis == 0, np.where(lane_dir > 0, 0.0, np.pi), lane_dir * np.pi / 2)
    return np.stack([x, y, heading, length, width, height], -1)


@dataclass
class _Region:
    """What a scene's agents live in: the world and the active region ``x_lo..x_hi, |y| <= y_lim``
    (``buildings``: those whose bounding circle comes within 3 m of it)."""

    world: World
    x_lo: float
    x_hi: float
    y_lim: float
    buildings: np.ndarray


@dataclass
class _Crowd:
    """Per-pedestrian state (one row per slot): fixed traits first, then what changes per step."""

    spawn_step: np.ndarray
    speed: np.ndarray
    radius: np.ndarray
    height: np.ndarray
    lat: np.ndarray
    jay: np.ndarray
    leader: np.ndarray
    follower: np.ndarray
    offset_local: np.ndarray
    pos: np.ndarray = field(init=False)
    vel: np.ndarray = field(init=False)
    heading: np.ndarray = field(init=False)
    axis: np.ndarray = field(init=False)
    side: np.ndarray = field(init=False)
    dirn: np.ndarray = field(init=False)
    mode: np.ndarray = field(init=False)
    idle_left: np.ndarray = field(init=False)
    wait_pos: np.ndarray = field(init=False)
    cross_to: np.ndarray = field(init=False)
    cw_idx: np.ndarray = field(init=False)
    post_axis: np.ndarray = field(init=False)
    post_side: np.ndarray = field(init=False)
    post_dir: np.ndarray = field(init=False)
    jaying: np.ndarray = field(init=False)
    decided: np.ndarray = field(init=False)
    zone_prev: np.ndarray = field(init=False)
    alive: np.ndarray = field(init=False)

    @property
    def n(self) -> int:
        return self.speed.shape[0]

    def formation(self, p: np.ndarray, h: np.ndarray) -> np.ndarray:
        """Each one's slot in its leader's formation, for positions ``p`` and headings ``h``."""
        leader, offset_local = self.leader, self.offset_local
        ch, sh = np.cos(h[leader]), np.sin(h[leader])
        ox = offset_local[:, 0] * ch - offset_local[:, 1] * sh
        oy = offset_local[:, 0] * sh + offset_local[:, 1] * ch
        return p[leader] + np.stack([ox, oy], -1)

    def start_wait(self, mask, wp, ct, k_idx, p_axis, p_side, p_dir) -> None:
        """Those in ``mask`` head for the kerb at ``wp`` to cross to ``ct`` over crosswalk
        ``k_idx`` (-1: none) and walk on along ``p_axis``, ``p_side``, ``p_dir`` afterwards."""
        self.mode = np.where(mask, WAIT, self.mode).astype(np.int8)
        self.wait_pos = np.where(mask[:, None], wp, self.wait_pos)
        self.cross_to = np.where(mask[:, None], ct, self.cross_to)
        self.cw_idx = np.where(mask, k_idx, self.cw_idx)
        self.post_axis = np.where(mask, p_axis, self.post_axis).astype(np.int8)
        self.post_side = np.where(mask, p_side, self.post_side)
        self.post_dir = np.where(mask, p_dir, self.post_dir)


@dataclass
class _Traffic:
    """Per-car state (index 0 the ego) on its lane (``s_car`` along the travel direction), and the
    stop lines (lane, s, which signal holds it)."""

    car_lane: np.ndarray
    la_axis: np.ndarray
    la_dir: np.ndarray
    la_lat: np.ndarray
    lane_lo: np.ndarray
    lane_hi: np.ndarray
    s_car: np.ndarray
    car_len: np.ndarray
    car_w: np.ndarray
    car_h: np.ndarray
    cruise: np.ndarray
    v_car: np.ndarray
    line_lane: np.ndarray
    line_s: np.ndarray
    line_sig: np.ndarray

    @property
    def m(self) -> int:
        return self.s_car.shape[0]

    def boxes(self) -> np.ndarray:
        """World boxes ``(M, 6)`` of the cars now."""
        return _car_boxes(
            self.s_car, self.la_axis, self.la_dir, self.la_lat, self.car_len, self.car_w, self.car_h
        )


def _spawn_slots(rng: np.random.Generator, params: CrowdParams, steps: int) -> _Crowd:
    """Slots of the people present at the start and of those spawned later; traits and groups
    (consecutive slots, leader first, same spawn step)."""
    t_total = steps * SIM_DT
    n0 = int(params.num)
    n_spawn = int(rng.poisson(params.spawn_rate * t_total)) if params.spawn_rate > 0 else 0
    n = n0 + n_spawn
    spawn_step = np.concatenate([np.zeros(n0, int), np.sort(rng.integers(1, steps, n_spawn))])
    speed = rng.uniform(0.8, 1.8, n)
    radius = rng.uniform(0.25, 0.33, n)
    height = rng.uniform(1.5, 1.9, n)
    lat = rng.uniform(0.2, 0.8, n)
    jay = rng.random(n) < params.jaywalk_prob
    leader = np.arange(n)
    gstart = rng.random(n) < params.group_prob / 2.2  # ~group_prob of people end up in groups
    gsize = rng.choice([2, 3], n, p=[0.7, 0.3])
    i = 0
    while i < n:  # set-up only (not per step)
        if gstart[i] and i + gsize[i] <= n and spawn_step[i] == spawn_step[i + gsize[i] - 1]:
            leader[i + 1 : i + gsize[i]] = i
            i += gsize[i]
        else:
            i += 1
    follower = leader != np.arange(n)
    rank = np.arange(n) - leader
    offset_local = np.stack([np.where(rank == 2, -0.8, 0.0), np.where(rank == 1, -0.75, 0.0)], -1)
    offset_local[rank == 2] = [-0.1, 0.75]
    speed = np.where(follower, speed[leader], speed)
    jay = np.where(follower, jay[leader], jay)
    return _Crowd(spawn_step, speed, radius, height, lat, jay, leader, follower, offset_local)


def _place_crowd(c: _Crowd, rng: np.random.Generator, reg: _Region, params: CrowdParams) -> None:
    """Initial places: main sidewalks (axis 0) or cross sidewalks (axis 1); the spawned ones at a
    region border, walking inwards; some stand all scene."""
    w, n, lat = reg.world, c.n, c.lat
    x_lo, x_hi, y_lim = reg.x_lo, reg.x_hi, reg.y_lim
    C, OUT, SW = w.curb, w.outer, w.sidewalk_width
    xi, Cx, CO = w.cross_x, w.cross_curb, w.cross_outer
    len_main = 2 * (x_hi - x_lo)
    len_cross = 4 * max(y_lim - OUT, 0.0)
    axis = (rng.random(n) < len_cross / (len_main + len_cross)).astype(np.int8)
    side = rng.choice([-1.0, 1.0], n)
    dirn = rng.choice([-1.0, 1.0], n)
    x = rng.uniform(x_lo, x_hi, n)
    away = np.abs(x - xi) < CO + 0.5
    x = np.where(away, xi + np.sign(x - xi + 1e-9) * (CO + rng.uniform(0.5, 5.0, n)), x)
    y0 = side * (C + lat * SW)
    yc = rng.choice([-1.0, 1.0], n) * rng.uniform(OUT + 0.5, max(y_lim, OUT + 1.0), n)
    pos = np.where(
        axis[:, None] == 0, np.stack([x, y0], -1), np.stack([xi + side * (Cx + lat * SW), yc], -1)
    )
    border = rng.integers(0, 4, n)  # 0: x_lo, 1: x_hi, 2: +y_lim, 3: -y_lim
    late = c.spawn_step > 0
    bx = np.where(border == 0, x_lo + 0.3, x_hi - 0.3)
    by = np.where(border == 2, y_lim - 0.3, -(y_lim - 0.3))
    pos_b = np.where(
        (border < 2)[:, None],
        np.stack([bx, side * (C + lat * SW)], -1),
        np.stack([xi + side * (Cx + lat * SW), by], -1),
    )
    c.pos = np.where(late[:, None], pos_b, pos)
    c.axis = np.where(late, (border >= 2).astype(np.int8), axis).astype(np.int8)
    c.side = side
    c.dirn = np.where(late, np.array([1.0, -1.0, -1.0, 1.0])[border], dirn)
    mode = np.where(rng.random(n) < params.standing_prob, STAND, WALK).astype(np.int8)
    c.mode = np.where(late, WALK, mode).astype(np.int8)
    c.idle_left = np.where(c.mode == STAND, np.inf, 0.0)
    c.wait_pos = c.pos.copy()
    c.cross_to = c.pos.copy()
    c.cw_idx = np.full(n, -1)
    c.post_axis, c.post_side, c.post_dir = c.axis.copy(), c.side.copy(), c.dirn.copy()
    c.jaying = np.zeros(n, bool)
    c.decided = np.zeros(n, bool)
    c.zone_prev = np.full(n, -1)


def _start_on_crosswalks(c: _Crowd, rng: np.random.Generator, reg: _Region) -> None:
    """Some walkers start mid-crossing on a random crosswalk (straight across it); then headings,
    formations and zero velocities."""
    w, n, lat, cw = reg.world, c.n, c.lat, reg.world.crosswalks
    C, SW = w.curb, w.sidewalk_width
    xi, Cx = w.cross_x, w.cross_curb
    late = c.spawn_step > 0
    k = cw.shape[0]
    on_cw = (c.mode == WALK) & ~late & ~c.follower & (rng.random(n) < START_ON_CROSSWALK)
    pick = rng.integers(0, k, n)
    frac = rng.uniform(-0.8, 0.8, n)
    c_sel = cw[pick]
    along_y = c_sel[:, 4] != G_CROSS  # crosswalk across the main street: walk along y
    start_xy = np.where(
        along_y[:, None],
        np.stack([c_sel[:, 0] + (lat - 0.5) * c_sel[:, 2], frac * C], -1),
        np.stack([xi + frac * Cx, c_sel[:, 1] + (lat - 0.5) * c_sel[:, 3]], -1),
    )
    to_y = np.where(c.dirn > 0, 1.0, -1.0)
    end_xy = np.where(
        along_y[:, None],
        np.stack([start_xy[:, 0], to_y * (C + lat * SW)], -1),
        np.stack([xi + to_y * (Cx + lat * SW), start_xy[:, 1]], -1),
    )
    c.pos = np.where(on_cw[:, None], start_xy, c.pos)
    c.cross_to = np.where(on_cw[:, None], end_xy, c.cross_to)
    c.mode = np.where(on_cw, CROSS, c.mode).astype(np.int8)
    c.cw_idx = np.where(on_cw, pick, c.cw_idx)
    # after the crossing: on along the sidewalk there
    c.post_axis = np.where(on_cw, np.where(along_y, 0, 1), c.post_axis).astype(np.int8)
    c.post_side = np.where(on_cw, to_y, c.post_side)
    c.post_dir = np.where(on_cw, rng.choice([-1.0, 1.0], n), c.post_dir)
    heading = np.where(c.axis == 0, np.where(c.dirn > 0, 0.0, np.pi), c.dirn * np.pi / 2)
    c.heading = np.where(c.mode == STAND, rng.uniform(-np.pi, np.pi, n), heading)
    c.pos = np.where(c.follower[:, None], c.formation(c.pos, c.heading), c.pos)
    c.vel = np.zeros((n, 2))
    c.alive = c.spawn_step == 0


def _init_traffic(
    rng: np.random.Generator,
    world: World,
    params: CrowdParams,
    ego_start: tuple[float, float],
    ego_cruise: float,
) -> _Traffic:
    """Cars on the four lanes (the ego first), spread out, with cruise speeds; the stop lines."""
    xi, CO, OUT = world.cross_x, world.cross_outer, world.outer
    cw = world.crosswalks
    lanes = np.array(
        [
            [0, 1, -world.lane_width / 2],
            [0, -1, world.lane_width / 2],
            [1, 1, xi + world.cross_lane / 2],
            [1, -1, xi - world.cross_lane / 2],
        ]
    )
    m = 1 + int(params.num_cars)
    car_lane = np.concatenate([[0], rng.choice(4, m - 1, p=[0.3, 0.3, 0.2, 0.2])]).astype(int)
    la_axis, la_dir, la_lat = lanes[car_lane, 0], lanes[car_lane, 1], lanes[car_lane, 2]
    lane_lo = np.where(la_axis == 0, np.where(la_dir > 0, world.x_lo, -world.x_hi), -world.y_lim)
    lane_hi = np.where(la_axis == 0, np.where(la_dir > 0, world.x_hi, -world.x_lo), world.y_lim)
    s_car = rng.uniform(lane_lo, lane_hi)
    s_car[0] = ego_start[0]
    # spread cars out: drop those within 10 m of an earlier car in the same lane (set-up only)
    for j in range(1, m):
        same = (car_lane[:j] == car_lane[j]) & (np.abs(s_car[:j] - s_car[j]) < 10.0)
        if same.any():
            s_car[j] = lane_lo[j] - 1000.0 * j  # parked far away: never seen
    car_len = np.concatenate([[EGO_LENGTH], rng.uniform(4.2, 4.9, m - 1)])
    car_w = np.concatenate([[EGO_WIDTH], rng.uniform(1.75, 1.95, m - 1)])
    car_h = np.concatenate([[EGO_HEIGHT], rng.uniform(1.4, 1.8, m - 1)])
    cruise = np.concatenate([[ego_cruise], rng.uniform(6.0, 11.0, m - 1)])
    v_car = cruise * rng.uniform(0.6, 1.0, m)
    v_car[0] = ego_cruise
    lines = [
        (0, xi - CO - STOP_LINE_GAP, 0),
        (1, -(xi + CO + STOP_LINE_GAP), 0),
        (2, -(OUT + STOP_LINE_GAP), 1),
        (3, -(OUT + STOP_LINE_GAP), 1),
    ]
    for c in cw[cw[:, 4] == G_MID]:
        lines += [(0, c[0] - c[2] - STOP_LINE_GAP, 2), (1, -(c[0] + c[2] + STOP_LINE_GAP), 2)]
    line_lane = np.array([a for a, _, _ in lines])
    line_s = np.array([b for _, b, _ in lines], np.float64)
    line_sig = np.array([c for _, _, c in lines])
    return _Traffic(
        car_lane, la_axis, la_dir, la_lat, lane_lo, lane_hi, s_car, car_len, car_w, car_h,
        cruise, v_car, line_lane, line_s, line_sig,
    )  # fmt: skip


def _near_buildings(world: World, x_lo: float, x_hi: float, y_lim: float) -> np.ndarray:
    """Buildings whose bounding circle comes within 3 m of the active region."""
    bb = world.buildings
    b_reach = np.hypot(bb[:, 3], bb[:, 4]) / 2 + 3.0
    near_b = (bb[:, 0] > x_lo - b_reach) & (bb[:, 0] < x_hi + b_reach)
    near_b &= np.abs(bb[:, 1]) < y_lim + b_reach
    return world.buildings[near_b]


def _behaviour(c: _Crowd, in_group: np.ndarray) -> np.ndarray:
    """Behaviour bits ``(N,)`` now (the leader's mode decides for its group)."""
    lmode = c.mode[c.leader]
    return (
        (lmode == CROSS) * B_CROSSING
        + ((lmode == CROSS) & c.jaying[c.leader]) * B_JAYWALKING
        + in_group * B_GROUP
        + ((lmode == WAIT) & (np.linalg.norm(c.vel, axis=-1) < 0.3)) * B_WAITING
        + (lmode == STAND) * B_STANDING
    ).astype(np.uint8)


def _step_cars(tr: _Traffic, c: _Crowd, sig: Signals, t: float, boxes_c: np.ndarray) -> np.ndarray:
    """Brake for the nearest obstacle ahead (red stop line, pedestrian, car), else speed up to
    cruise; move; wrap the others at their lane's end. Returns which cars are moving."""
    m, car_len, car_w = tr.m, tr.car_len, tr.car_w
    la_axis, la_dir, la_lat = tr.la_axis, tr.la_dir, tr.la_lat
    s_car, v_car = tr.s_car, tr.v_car
    main_g, cross_g = sig.car_green(t)
    red_by_sig = np.array([not main_g, not cross_g, sig.mid_car_red(t)])
    ahead = np.full(m, np.inf)
    # red stop lines this car can still stop at
    same_lane = tr.line_lane[None, :] == tr.car_lane[:, None]
    g = tr.line_s[None, :] - (s_car[:, None] + car_len[:, None] / 2)
    can_stop = g > v_car[:, None] ** 2 / (2 * CAR_BRAKE) - 0.5
    use = same_lane & red_by_sig[tr.line_sig][None, :] & (g > -0.5) & can_stop
    ahead = np.minimum(ahead, np.where(use, g, np.inf).min(1, initial=np.inf))
    # pedestrians in the corridor
    pa = np.where(c.alive)[0]
    if pa.size:
        pp, rad = c.pos[pa], c.radius[pa][None]
        p_s = np.where(la_axis[:, None] == 0, pp[None, :, 0], pp[None, :, 1]) * la_dir[:, None]
        p_l = np.where(la_axis[:, None] == 0, pp[None, :, 1], pp[None, :, 0])
        corr = np.abs(p_l - la_lat[:, None]) < car_w[:, None] / 2 + rad + 0.4
        gp = p_s - s_car[:, None] - car_len[:, None] / 2 - rad - 1.5
        ok = corr & (p_s > s_car[:, None]) & (gp < 40)
        ahead = np.minimum(ahead, np.where(ok, gp, np.inf).min(1, initial=np.inf))
    # other cars
    o_s = (
        np.where(la_axis[:, None] == 0, boxes_c[None, :, 0], boxes_c[None, :, 1]) * la_dir[:, None]
    )
    o_l = np.where(la_axis[:, None] == 0, boxes_c[None, :, 1], boxes_c[None, :, 0])
    same_ax = la_axis[:, None] == la_axis[None, :]
    ext_l = np.where(same_ax, car_w[None] / 2, car_len[None] / 2)
    ext_s = np.where(same_ax, car_len[None] / 2, car_w[None] / 2)
    corr = np.abs(o_l - la_lat[:, None]) < car_w[:, None] / 2 + ext_l + 0.3
    gc = o_s - s_car[:, None] - car_len[:, None] / 2 - ext_s - 2.0
    ok = corr & (o_s > s_car[:, None]) & ~np.eye(m, dtype=bool)
    ahead = np.minimum(ahead, np.where(ok, gc, np.inf).min(1, initial=np.inf))
    v_des = np.minimum(tr.cruise, np.sqrt(2 * CAR_COMFORT * np.maximum(ahead, 0.0)))
    v_car = np.where(
        v_des < v_car,
        np.maximum(v_des, v_car - CAR_BRAKE * SIM_DT),
        np.minimum(v_des, v_car + CAR_ACCEL * SIM_DT),
    )
    s_car = s_car + v_car * SIM_DT
    wrap = (s_car > tr.lane_hi) & (np.arange(m) > 0)
    tr.s_car, tr.v_car = np.where(wrap, tr.lane_lo, s_car), v_car
    return v_car > 1.0


def _zones(c: _Crowd, reg: _Region, walk: np.ndarray):
    """Walkers entering a corner square towards the intersection (``corner0``: on the main
    sidewalks, ``corner1``: on the cross ones) or at a mid-block crosswalk (``in_mid``, which
    one: ``mid_sel``); ``zone`` 0 / 1 / -1 (none)."""
    w, cw = reg.world, reg.world.crosswalks
    C, OUT, xi, CO = w.curb, w.outer, w.cross_x, w.cross_outer
    px, py, axis, dirn = c.pos[:, 0], c.pos[:, 1], c.axis, c.dirn
    d_int = dirn * (xi - px)
    corner0 = walk & (axis == 0) & (d_int > 0) & (d_int < CO - 0.2) & (np.abs(py) > C)
    corner1 = walk & (axis == 1) & (dirn * py < 0) & (np.abs(py) < OUT - 0.2) & (np.abs(py) > C)
    mid_k = np.flatnonzero(cw[:, 4] >= G_MID)
    in_mid = np.zeros(c.n, bool)
    mid_sel = np.zeros(c.n, int)
    for kk in mid_k:  # at most one mid-block crosswalk
        here = walk & (axis == 0) & (np.abs(px - cw[kk, 0]) < cw[kk, 2] - 0.3)
        in_mid |= here
        mid_sel = np.where(here, kk, mid_sel)
    zone = np.where(corner0 | corner1, 0, np.where(in_mid, 1, -1))
    return corner0, corner1, in_mid, mid_sel, zone


def _corner_turns(
    c: _Crowd, reg: _Region, c0: np.ndarray, c1: np.ndarray, choice: np.ndarray, rnd_dir
) -> None:
    """The corner decisions of those freshly at a corner (``c0`` on a main sidewalk: 0 straight
    across the cross street, 1 turn out, 2 cross main; ``c1`` on a cross sidewalk: 0 straight
    across main, 1 turn onto main, 2 cross the cross street; 3 pauses, see :func:`_pauses`)."""
    w = reg.world
    C, SW, xi, Cx = w.curb, w.sidewalk_width, w.cross_x, w.cross_curb
    px, py, lat = c.pos[:, 0], c.pos[:, 1], c.lat
    sy = np.sign(py + 1e-9)
    sx = np.sign(px - xi + 1e-9)
    k_cross = 2 + (sy > 0)  # G_CROSS crosswalk on this side of the main street
    k_main = (sx > 0).astype(int)  # G_MAIN crosswalk on this side of the cross street
    dirn = c.dirn
    m_ = c0 & (choice == 0)
    wp, ct = np.stack([xi - dirn * (Cx + 0.35), py], -1), np.stack([xi + dirn * (Cx + 0.5), py], -1)
    c.start_wait(m_, wp, ct, k_cross, 0, c.side, dirn)
    m_ = c0 & (choice == 1)
    c.axis = np.where(m_, 1, c.axis).astype(np.int8)
    c.side = np.where(m_, -dirn, c.side)
    c.dirn = dirn = np.where(m_, sy, dirn)
    m_ = c0 & (choice == 2)
    xw = xi - dirn * (Cx + lat * SW)
    wp, ct = np.stack([xw, sy * (C + 0.35)], -1), np.stack([xw, -sy * (C + lat * SW)], -1)
    c.start_wait(m_, wp, ct, k_main, 0, -sy, rnd_dir)
    m_ = c1 & (choice == 0)
    wp, ct = np.stack([px, sy * (C + 0.35)], -1), np.stack([px, -sy * (C + 0.5)], -1)
    c.start_wait(m_, wp, ct, k_main, 1, c.side, dirn)
    m_ = c1 & (choice == 1)
    c.axis = np.where(m_, 0, c.axis).astype(np.int8)
    c.side = np.where(m_, sy, c.side)
    c.dirn = np.where(m_, sx, dirn)
    m_ = c1 & (choice == 2)
    yw = sy * (C + lat * SW)
    wp, ct = (
        np.stack([xi + sx * (Cx + 0.35), yw], -1),
        np.stack([xi - sx * (Cx + lat * SW), yw], -1),
    )
    c.start_wait(m_, wp, ct, k_cross, 0, sy, -sx)


def _mid_block(c, reg, params, walk, zone, mid, rnd_dir, u) -> None:
    """Crossings away from the intersection: at the mid-block crosswalk (``mid``: freshly there,
    its index; with ``crossing_prob``) and jaywalks outside crosswalks, away from the
    intersection and parked cars (jaywalkers, at :data:`JAYWALK_HAZARD` per second)."""
    w, cw = reg.world, reg.world.crosswalks
    C, SW, xi, CO = w.curb, w.sidewalk_width, w.cross_x, w.cross_outer
    px, py, lat = c.pos[:, 0], c.pos[:, 1], c.lat
    sy = np.sign(py + 1e-9)
    at_mid, mid_sel = mid
    m_ = at_mid & (u[:, 2] < params.crossing_prob)
    wp, ct = np.stack([px, sy * (C + 0.35)], -1), np.stack([px, -sy * (C + lat * SW)], -1)
    c.start_wait(m_, wp, ct, mid_sel, 0, -sy, rnd_dir)
    free = np.abs(px - xi) > CO + 4.0
    if cw.shape[0] > 4:
        free &= np.abs(px - cw[4, 0]) > cw[4, 2] + 2.0
    if w.cars.shape[0]:
        free &= (np.abs(px[:, None] - w.cars[None, :, 0]) > 4.0).all(1)
    jw = walk & (c.axis == 0) & (zone < 0) & c.jay & free & (u[:, 3] < JAYWALK_HAZARD * SIM_DT)
    jw &= c.mode == WALK
    wp, ct = np.stack([px, sy * (C + 0.35)], -1), np.stack([px, -sy * (C + lat * SW)], -1)
    c.start_wait(jw, wp, ct, -1, 0, -sy, c.dirn)


def _pauses(c: _Crowd, walk: np.ndarray, pause: np.ndarray, u: np.ndarray) -> None:
    """Walkers pause now and then (and at a corner by choice) for 2-8 s, then walk on."""
    idle_start = (walk & (c.mode == WALK) & (u[:, 4] < IDLE_HAZARD * SIM_DT)) | pause
    c.mode = np.where(idle_start, STAND, c.mode).astype(np.int8)
    idle_left = np.where(idle_start, 2.0 + 6.0 * u[:, 2], c.idle_left)
    c.idle_left = np.where(c.mode == STAND, idle_left - SIM_DT, idle_left)
    resume = (c.mode == STAND) & (c.idle_left <= 0)
    c.mode = np.where(resume, WALK, c.mode).astype(np.int8)
    c.decided &= ~resume


def _cross_or_arrive(c, reg, sig, t, lead, boxes_c, moving_car) -> None:
    """WAIT -> CROSS at the kerb with the walk signal (or a jaywalker) and a gap in the traffic;
    CROSS -> WALK on arrival."""
    cw = reg.world.crosswalks
    green = sig.ped_green(cw[:, 4], t)
    sig_ok = np.where(c.cw_idx >= 0, green[np.maximum(c.cw_idx, 0)], False)
    wait_pos = c.wait_pos
    d_car = np.hypot(
        wait_pos[:, None, 0] - boxes_c[None, :, 0], wait_pos[:, None, 1] - boxes_c[None, :, 1]
    )
    gap_ok = ~((d_car < GAP_DISTANCE) & moving_car[None]).any(1)
    # at its place on the kerb, or queued behind it and standing
    d_wait = np.linalg.norm(c.pos - wait_pos, axis=-1)
    at_kerb = (d_wait < 0.5) | ((d_wait < 2.5) & (np.linalg.norm(c.vel, axis=-1) < 0.2))
    go = lead & (c.mode == WAIT) & at_kerb & gap_ok & (sig_ok | c.jay)
    c.jaying = np.where(go, ~sig_ok, c.jaying)
    c.mode = np.where(go, CROSS, c.mode).astype(np.int8)
    arrived = lead & (c.mode == CROSS) & (np.linalg.norm(c.pos - c.cross_to, axis=-1) < 0.4)
    c.mode = np.where(arrived, WALK, c.mode).astype(np.int8)
    c.axis = np.where(arrived, c.post_axis, c.axis).astype(np.int8)
    c.side = np.where(arrived, c.post_side, c.side)
    c.dirn = np.where(arrived, c.post_dir, c.dirn)
    c.jaying &= ~arrived
    c.decided &= ~arrived
    c.zone_prev = np.where(arrived, -1, c.zone_prev)


def _decide(c, reg, rng, params, sig, t, boxes_c, moving_car) -> None:
    """One step of the leaders' decisions (one ``(N, 5)`` draw of uniforms per step)."""
    lead = ~c.follower & c.alive
    u = rng.random((c.n, 5))
    choice = np.searchsorted(np.cumsum(CORNER_CHOICES), u[:, 0] * 0.999999)
    rnd_dir = np.where(u[:, 1] < 0.5, -1.0, 1.0)
    walk = lead & (c.mode == WALK)
    corner0, corner1, in_mid, mid_sel, zone = _zones(c, reg, walk)
    c.decided &= zone == c.zone_prev
    c.zone_prev = zone
    fresh = (zone >= 0) & ~c.decided
    c.decided |= fresh
    _corner_turns(c, reg, corner0 & fresh, corner1 & fresh, choice, rnd_dir)
    pause = (corner0 | corner1) & fresh & (choice == 3)
    _mid_block(c, reg, params, walk, zone, (in_mid & fresh, mid_sel), rnd_dir, u)
    _pauses(c, walk, pause, u)
    _cross_or_arrive(c, reg, sig, t, lead, boxes_c, moving_car)


def _desired_velocity(c: _Crowd, reg: _Region) -> tuple[np.ndarray, np.ndarray]:
    """Desired velocities ``(N, 2)`` (along the sidewalk, to the kerb, across; followers: the
    leader's plus a pull to their slot) and each one's distance to its kerb / crossing target."""
    w, n, lat, side, speed = reg.world, c.n, c.lat, c.side, c.speed
    C, SW, xi, Cx = w.curb, w.sidewalk_width, w.cross_x, w.cross_curb
    px, py, axis, dirn, mode = c.pos[:, 0], c.pos[:, 1], c.axis, c.dirn, c.mode
    v_des = np.zeros((n, 2))
    walk = mode == WALK
    lat_y = side * (C + lat * SW)
    lat_x = xi + side * (Cx + lat * SW)
    v_des[:, 0] = np.where(axis == 0, dirn * speed, np.clip(1.0 * (lat_x - px), -0.6, 0.6))
    v_des[:, 1] = np.where(axis == 0, np.clip(1.0 * (lat_y - py), -0.6, 0.6), dirn * speed)
    v_des *= walk[:, None]
    tgt = np.where((mode == WAIT)[:, None], c.wait_pos, c.cross_to)
    d = tgt - c.pos
    dn = np.linalg.norm(d, axis=-1)
    sp = np.where(mode == WAIT, np.minimum(speed, 1.5 * dn), 1.1 * speed)
    goal = (d / np.maximum(dn, 1e-9)[:, None]) * sp[:, None]
    v_des = np.where(((mode == WAIT) | (mode == CROSS))[:, None], goal, v_des)
    slot = c.formation(c.pos, c.heading)
    v_f = v_des[c.leader] + 1.5 * (slot - c.pos)
    return np.where(c.follower[:, None], v_f, v_des), dn


def _integrate(c, reg, v_des, dn, boxes_c, st) -> None:
    """Social forces, one Euler step (no step into a building or car body), headings, and
    despawning of those (and their groups) who left the region."""
    pos, vel, alive, radius, leader, follower = (
        c.pos,
        c.vel,
        c.alive,
        c.radius,
        c.leader,
        c.follower,
    )
    diff = pos[:, None, :] - pos[None, :, :]
    dist = np.sqrt((diff**2).sum(-1)) + np.eye(c.n) * 1e3
    rr = radius[:, None] + radius[None, :]
    pair = alive[:, None] & alive[None, :] & (dist < 2.0)
    mag = np.where(pair, PED_A * np.exp((rr - dist) / PED_B), 0.0)
    f = (mag[..., None] * diff / np.maximum(dist, 1e-6)[..., None]).sum(1)
    fw, _ = _box_push(pos, reg.buildings, radius, WALL_A, WALL_B)
    car_all = np.concatenate([reg.world.cars, boxes_c], 0)
    fc, _ = _box_push(pos, car_all, radius, CAR_A, CAR_B)
    lmode = c.mode[leader]
    still = (lmode == STAND) | ((lmode == WAIT) & (dn < 0.5))
    # idle people are nudged less; one waiting at its place on the kerb holds it
    anchored = (lmode == WAIT) & (dn < 0.5) & ~follower
    gain = np.where(anchored, 0.0, np.where(still, 0.3, 1.0))
    acc = (v_des - vel) / TAU + (f + fw + fc) * gain[:, None]
    vel = vel + acc * SIM_DT
    vmax = np.where(follower, 2.2, 1.4 * c.speed)
    vn = np.linalg.norm(vel, axis=-1)
    vel = vel * np.minimum(1.0, vmax / np.maximum(vn, 1e-9))[:, None]
    vel = vel * alive[:, None]
    new = pos + vel * SIM_DT
    _, hit_b = _box_push(new, reg.buildings, radius, 0.0, 1.0)
    _, hit_c = _box_push(new, car_all, radius, 0.0, 1.0)
    _, was_c = _box_push(pos, car_all, radius, 0.0, 1.0)
    block = hit_b | (hit_c & ~was_c)
    vel = np.where(block[:, None], 0.0, vel)
    pos = np.where(block[:, None], pos, new)
    moving = np.linalg.norm(vel, axis=-1) > 0.2
    c.heading = np.where(moving, np.arctan2(vel[:, 1], vel[:, 0]), c.heading)
    inside = (pos[:, 0] >= reg.x_lo) & (pos[:, 0] <= reg.x_hi) & (np.abs(pos[:, 1]) <= reg.y_lim)
    gone = alive & ~inside
    gone = gone | gone[leader]  # a group leaves together
    alive = alive & ~gone & (c.spawn_step <= st)
    c.pos = np.where((~alive & (c.spawn_step <= st))[:, None], pos - vel * SIM_DT, pos)
    c.vel, c.alive = vel * alive[:, None], alive


def simulate_agents(
    world: World,
    rng: np.random.Generator,
    params: CrowdParams,
    steps: int,
    region: tuple[float, float, float],
    ego_start: tuple[float, float] = (0.0, 0.0),
    ego_cruise: float = 0.0,
    warmup_steps: int = 0,
) -> tuple[PedTracks, np.ndarray, np.ndarray]:
    """Simulate pedestrians and cars for ``warmup_steps + steps`` steps and return the last
    ``steps`` (the warm-up lets queues at kerbs and signals, crossings and spawns reach a steady
    state before the first recorded step). ``ego_start`` is the ego's place at the first warm-up
    step.

    ``region = (x_lo, x_hi, y_lim)``: pedestrians live in ``x_lo <= x <= x_hi``, ``|y| <= y_lim``.
    Returns the pedestrian tracks, the ego poses ``(S, 3)`` and the other cars' boxes
    ``(S, M, 6)`` (world frame; the ego, car 0, excluded).
    """
    x_lo, x_hi, y_lim = region
    recorded, w0 = steps, int(warmup_steps)
    steps = steps + w0
    reg = _Region(world, x_lo, x_hi, y_lim, _near_buildings(world, x_lo, x_hi, y_lim))
    c = _spawn_slots(rng, params, steps)
    _place_crowd(c, rng, reg, params)
    _start_on_crosswalks(c, rng, reg)
    tr = _init_traffic(rng, world, params, ego_start, ego_cruise)
    n, m = c.n, tr.m
    xy_out = np.zeros((recorded, n, 2))
    head_out = np.zeros((recorded, n))
    alive_out = np.zeros((recorded, n), bool)
    mode_out = np.zeros((recorded, n), np.int8)
    beh_out = np.zeros((recorded, n), np.uint8)
    cars_out = np.zeros((recorded, m, 6))
    in_group = np.zeros(n, bool)
    in_group[c.leader[c.follower]] = True
    in_group |= c.follower
    for st in range(steps):
        t = st * SIM_DT
        c.alive = c.alive | (c.spawn_step == st)
        boxes_c = tr.boxes()
        r = st - w0
        if r >= 0:
            xy_out[r], head_out[r], alive_out[r] = c.pos, c.heading, c.alive
            mode_out[r], beh_out[r] = c.mode[c.leader], _behaviour(c, in_group)
            cars_out[r] = boxes_c
        moving_car = _step_cars(tr, c, world.signals, t, boxes_c)
        _decide(c, reg, rng, params, world.signals, t, boxes_c, moving_car)
        v_des, dn = _desired_velocity(c, reg)
        _integrate(c, reg, v_des, dn, boxes_c, st)
    ego = np.zeros((recorded, 3))
    ego[:, :2] = cars_out[:, 0, :2]
    ego[:, 2] = 0.0
    ego[:, 1] = ego_start[1]
    peds = PedTracks(xy_out, head_out, alive_out, mode_out, c.radius, c.height, beh_out, c.leader)
    return peds, ego, cars_out[:, 1:]


__all__ = [
    "B_CROSSING",
    "B_GROUP",
    "B_JAYWALKING",
    "B_STANDING",
    "B_WAITING",
    "SIM_DT",
    "CrowdParams",
    "PedTracks",
    "simulate_agents",
]
