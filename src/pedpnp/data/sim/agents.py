"""SimTown pedestrians: a vectorised rule-based crowd on the street of :mod:`.world`.

Each pedestrian has a preferred speed (0.8-1.8 m/s), a radius and a height, and one of three modes:

* ``WALK``: along its sidewalk in direction ``+x`` or ``-x``, keeping a personal lateral offset.
  On entering a crosswalk's x-span it decides once, with probability ``crossing_prob``, to cross
  (the multimodality a forecaster must capture); otherwise it carries on along the sidewalk.
* ``CROSS``: across the carriageway to the far sidewalk, drifting towards the crosswalk's centre
  line; on arrival it walks on along the new sidewalk, in a random direction.
* ``STAND``: still for the whole scene (waiting, chatting), a share ``standing_prob``.

Pedestrians repel each other within 0.8 m (a soft social force), never walk into buildings and never
step into the ego car's footprint (they wait). The ego car is simulated in the same loop: it drives
along its lane towards a cruise speed (+1.5 m/s^2) and brakes (-4 m/s^2, to a stop if need be) while
a pedestrian stands in its lane within stopping distance, so crossers make it yield.
A pedestrian leaving the street section ``[x_lo, x_hi]`` despawns for good (``alive`` False).
Fixed step :data:`SIM_DT`; one Python loop over time steps, everything else vectorised over people.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .world import World

SIM_DT = 0.1
WALK, CROSS, STAND = 0, 1, 2
#: Share of (non-standing) pedestrians that start on a crosswalk, mid-crossing.
START_ON_CROSSWALK = 0.1
REPULSION_RANGE = 0.8
REPULSION_GAIN = 1.5
EGO_LENGTH, EGO_WIDTH = 4.6, 1.9
EGO_ACCEL, EGO_BRAKE = 1.5, 4.0


@dataclass
class PedTracks:
    """World-frame tracks of ``N`` pedestrians over ``S`` steps of :data:`SIM_DT`.

    ``xy (S, N, 2)``, ``heading (S, N)``, ``alive (S, N)`` bool, ``mode (S, N)`` int8,
    ``radius (N,)``, ``height (N,)``. Positions freeze once a pedestrian despawns.
    """

    xy: np.ndarray
    heading: np.ndarray
    alive: np.ndarray
    mode: np.ndarray
    radius: np.ndarray
    height: np.ndarray

    def cylinders(self, step: int) -> tuple[np.ndarray, np.ndarray]:
        """Cylinders ``(C, 4)`` ``x, y, radius, height`` of the pedestrians alive at ``step``, and
        their indices ``(C,)``."""
        idx = np.flatnonzero(self.alive[step])
        cyl = np.concatenate(
            [self.xy[step, idx], self.radius[idx, None], self.height[idx, None]], 1
        )
        return cyl, idx


def simulate_pedestrians(
    world: World,
    rng: np.random.Generator,
    num: int,
    steps: int,
    x_lo: float,
    x_hi: float,
    crossing_prob: float,
    standing_prob: float,
    ego_start: tuple[float, float] = (0.0, 0.0),
    ego_cruise: float = 0.0,
) -> tuple[PedTracks, np.ndarray]:
    """Spawn ``num`` pedestrians in ``[x_lo, x_hi]`` and simulate ``steps`` steps (step 0 = spawn)
    together with the ego car (heading +x, starting at ``ego_start`` at ``ego_cruise`` m/s).

    Returns the tracks and the ego poses ``(steps, 3)`` in the world.
    """
    n = num
    curb, outer = world.curb, world.outer
    speed = rng.uniform(0.8, 1.8, n)
    radius = rng.uniform(0.25, 0.33, n)
    height = rng.uniform(1.5, 1.9, n)
    side = rng.choice([-1.0, 1.0], n)  # which sidewalk (sign of y)
    # personal lateral position inside the sidewalk, as a fraction of its width
    lat = curb + rng.uniform(0.2, 0.8, n) * world.sidewalk_width
    direction = rng.choice([-1.0, 1.0], n)
    mode = np.where(rng.random(n) < standing_prob, STAND, WALK).astype(np.int8)
    x = rng.uniform(x_lo, x_hi, n)
    y = side * lat

    # some walkers start mid-crossing on a crosswalk
    k = world.crosswalks.size
    on_cw = (mode == WALK) & (rng.random(n) < START_ON_CROSSWALK) & (k > 0)
    cw_pick = rng.integers(0, max(k, 1), n)
    cw_x = world.crosswalks[cw_pick] if k else np.zeros(n)
    cand = np.stack([cw_x + rng.uniform(-1.5, 1.5, n), rng.uniform(-curb, curb, n)], -1)
    on_cw &= ~_in_ego(cand, np.asarray(ego_start, np.float64), radius + 0.3)
    x = np.where(on_cw, cand[:, 0], x)
    y = np.where(on_cw, cand[:, 1], y)
    mode = np.where(on_cw, CROSS, mode).astype(np.int8)
    # a crosser is heading away from ``side`` (its origin side)
    last_cw = np.where(on_cw, cw_pick, -1)
    cross_cw = np.where(on_cw, cw_pick, 0)

    heading = np.where(mode == CROSS, np.arctan2(-side, 0.0), np.where(direction > 0, 0.0, np.pi))
    heading = np.where(mode == STAND, rng.uniform(-np.pi, np.pi, n), heading)

    xy_out = np.zeros((steps, n, 2))
    head_out = np.zeros((steps, n))
    alive_out = np.zeros((steps, n), bool)
    mode_out = np.zeros((steps, n), np.int8)
    ego_out = np.zeros((steps, 3))
    ego = np.array(ego_start, np.float64)
    ego_v = float(ego_cruise)
    alive = np.ones(n, bool)
    pos = np.stack([x, y], -1)
    for s in range(steps):
        xy_out[s], head_out[s], alive_out[s], mode_out[s] = pos, heading, alive, mode
        ego_out[s, :2] = ego
        # ego: brake for anyone in its lane within stopping distance (+ margin), else speed up
        ahead = pos[:, 0] - ego[0] - EGO_LENGTH / 2
        stop_dist = ego_v**2 / (2 * EGO_BRAKE) + 2.5
        in_lane = np.abs(pos[:, 1] - ego[1]) < EGO_WIDTH / 2 + radius + 0.4
        blocked = bool((alive & in_lane & (ahead > -0.5) & (ahead < stop_dist)).any())
        ego_v = (
            max(0.0, ego_v - EGO_BRAKE * SIM_DT)
            if blocked
            else min(ego_cruise, ego_v + EGO_ACCEL * SIM_DT)
        )
        ego = ego + np.array([ego_v * SIM_DT, 0.0])
        # decisions on entering a crosswalk span
        here = world.on_crosswalk_x(pos[:, 0], margin=0.5)
        u = rng.random(n)
        new_dir = rng.choice([-1.0, 1.0], n)
        fresh = (mode == WALK) & (here >= 0) & (here != last_cw)
        start = fresh & (u < crossing_prob)
        last_cw = np.where(here >= 0, np.where(mode == WALK, here, last_cw), -1)
        cross_cw = np.where(start, here, cross_cw)
        mode = np.where(start, CROSS, mode).astype(np.int8)
        # arrival on the far sidewalk
        arrived = (mode == CROSS) & (pos[:, 1] * side < 0) & (np.abs(pos[:, 1]) > curb + 0.3)
        side = np.where(arrived, -side, side)
        direction = np.where(arrived, new_dir, direction)
        mode = np.where(arrived, WALK, mode).astype(np.int8)

        # desired velocities
        v = np.zeros((n, 2))
        walk = mode == WALK
        v[:, 0] = np.where(walk, direction * speed, 0.0)
        v[:, 1] = np.where(walk, np.clip(1.0 * (side * lat - pos[:, 1]), -0.5, 0.5), 0.0)
        cross = mode == CROSS
        target_x = world.crosswalks[cross_cw] if k else pos[:, 0]
        v[:, 0] = np.where(cross, np.clip(0.8 * (target_x - pos[:, 0]), -0.4, 0.4), v[:, 0])
        v[:, 1] = np.where(cross, -side * speed, v[:, 1])

        # soft repulsion between living pedestrians
        diff = pos[:, None, :] - pos[None, :, :]
        dist = np.sqrt((diff**2).sum(-1)) + np.eye(n) * 1e3
        pair = alive[:, None] & alive[None, :] & (dist < REPULSION_RANGE)
        push = np.where(pair, (REPULSION_RANGE - dist) / np.maximum(dist, 1e-3), 0.0)
        v = v + REPULSION_GAIN * (push[..., None] * diff).sum(1) * (mode != STAND)[:, None]
        vmax = 1.4 * speed
        vn = np.linalg.norm(v, axis=-1)
        v = v * np.minimum(1.0, vmax / np.maximum(vn, 1e-9))[:, None]
        v = v * alive[:, None]

        moving = np.linalg.norm(v, axis=-1) > 0.2
        heading = np.where(moving, np.arctan2(v[:, 1], v[:, 0]), heading)
        new = pos + v * SIM_DT
        new[:, 1] = np.clip(new[:, 1], -(outer - radius), outer - radius)
        # wait rather than step into the ego car (one already inside may walk out)
        into_ego = _in_ego(new, ego, radius + 0.2) & ~_in_ego(pos, ego, radius + 0.2)
        pos = np.where(into_ego[:, None], pos, new)
        alive = alive & (pos[:, 0] >= x_lo) & (pos[:, 0] <= x_hi)
        pos = np.where(alive[:, None], pos, xy_out[s])
    return PedTracks(xy_out, head_out, alive_out, mode_out, radius, height), ego_out


def _in_ego(xy: np.ndarray, ego_xy: np.ndarray, margin: np.ndarray) -> np.ndarray:
    """``(N,)`` bool: points ``(N, 2)`` within ``margin`` of the ego footprint (heading +x)."""
    return (np.abs(xy[:, 0] - ego_xy[0]) < EGO_LENGTH / 2 + margin) & (
        np.abs(xy[:, 1] - ego_xy[1]) < EGO_WIDTH / 2 + margin
    )
