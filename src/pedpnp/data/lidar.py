"""A spinning multi-beam LiDAR as a vectorised 3D ray caster.

Every ray of a revolution is intersected with every object at once (``rays x objects`` arrays): the
ground plane ``z = 0``, oriented boxes (buildings, parked cars; slab method in each box's frame,
standing on the ground) and vertical cylinders (pedestrians; quadratic for the side, plane for the
top cap). The nearest hit per ray wins, so occlusion emerges from the geometry. Ranges get Gaussian
noise, a random share of rays drop out, rays with no hit within ``max_range`` return nothing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Hit kinds returned by :func:`cast_rays`.
MISS, GROUND, BOX, CYLINDER = -1, 0, 1, 2


@dataclass(frozen=True)
class LidarSpec:
    """Sensor model. Angles in degrees; the sensor sits ``sensor_height`` m above the ground."""

    beams: int = 32
    fov_up: float = 3.0
    fov_down: float = -25.0
    azimuth_steps: int = 720
    max_range: float = 60.0
    range_noise: float = 0.02
    dropout: float = 0.05
    sensor_height: float = 1.8
    #: Explicit beam elevations (degrees, ascending); None = ``beams`` evenly over the fov.
    elevations: tuple[float, ...] | None = None

    def beam_elevations(self) -> np.ndarray:
        """Beam elevation angles ``(beams,)`` in degrees."""
        if self.elevations is not None:
            return np.asarray(self.elevations, np.float64)
        return np.linspace(self.fov_down, self.fov_up, self.beams)


def _hdl64_elevations() -> tuple[float, ...]:
    """HDL-64E (KITTI's sensor): upper block +2 to -8.33 deg at 1/3 deg, lower block -8.83 to
    -24.33 deg at 1/2 deg (32 beams each)."""
    upper = np.linspace(-8.33, 2.0, 32)
    lower = np.linspace(-24.33, -8.83, 32)
    return tuple(float(round(v, 4)) for v in np.concatenate([lower, upper]))


#: Sensor presets for ``SimConfig.lidar_model``: beams, fov and (optionally) explicit elevations.
#: ``hdl32``: Velodyne HDL-32E (nuScenes' sensor), +10.67 to -30.67 deg evenly; ``hdl64``:
#: HDL-64E (KITTI), non-uniform; ``vlp16``: VLP-16, +-15 deg at 2 deg.
LIDAR_PRESETS: dict[str, dict] = {
    "hdl32": {"beams": 32, "fov_up": 10.67, "fov_down": -30.67, "elevations": None},
    "hdl64": {"beams": 64, "fov_up": 2.0, "fov_down": -24.33, "elevations": _hdl64_elevations()},
    "vlp16": {"beams": 16, "fov_up": 15.0, "fov_down": -15.0, "elevations": None},
}


def ray_directions(spec: LidarSpec, heading: float = 0.0, phase: float = 0.0) -> np.ndarray:
    """Unit ray directions ``(beams * azimuth_steps, 3)`` in the world, sensor yawed by ``heading``.

    ``phase`` (radians) offsets the azimuth of the first ray.
    """
    elev = np.deg2rad(spec.beam_elevations())
    az = heading + phase + np.arange(spec.azimuth_steps) * (2 * np.pi / spec.azimuth_steps)
    ce, se = np.cos(elev)[:, None], np.sin(elev)[:, None]
    d = np.stack(
        [ce * np.cos(az)[None], ce * np.sin(az)[None], np.broadcast_to(se, (elev.size, az.size))],
        -1,
    )
    return d.reshape(-1, 3)


def _safe(d: np.ndarray) -> np.ndarray:
    """Direction components with exact zeros nudged so slab divisions stay finite."""
    return np.where(np.abs(d) < 1e-12, 1e-12, d)


def box_distance(origin: np.ndarray, dirs: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Entry distance of rays ``(..., 3)`` from ``origin`` into boxes ``(..., 6)`` (broadcast);
    inf = miss.

    Boxes are ``cx, cy, heading, length, width, height`` standing on ``z = 0``; slab method in the
    box frame. A ray starting inside a box does not hit it.
    """
    c, s = np.cos(boxes[..., 2]), np.sin(boxes[..., 2])
    ox, oy = origin[0] - boxes[..., 0], origin[1] - boxes[..., 1]
    dx, dy, dz = dirs[..., 0], dirs[..., 1], dirs[..., 2]
    t_near = np.full(np.broadcast_shapes(dx.shape, c.shape), -np.inf)
    t_far = np.full_like(t_near, np.inf)
    axes = (
        (ox * c + oy * s, dx * c + dy * s, boxes[..., 3] / 2, -boxes[..., 3] / 2),
        (-ox * s + oy * c, -dx * s + dy * c, boxes[..., 4] / 2, -boxes[..., 4] / 2),
        (np.asarray(origin[2]), dz, boxes[..., 5], np.zeros_like(boxes[..., 5])),
    )
    for o, d, hi, lo in axes:
        inv = 1.0 / _safe(d)
        t1, t2 = (lo - o) * inv, (hi - o) * inv
        t_near = np.maximum(t_near, np.minimum(t1, t2))
        t_far = np.minimum(t_far, np.maximum(t1, t2))
    return np.where((t_far >= t_near) & (t_near > 0), t_near, np.inf)


def cylinder_distance(origin: np.ndarray, dirs: np.ndarray, cyl: np.ndarray) -> np.ndarray:
    """Entry distance of rays ``(..., 3)`` into vertical cylinders ``(..., 4)`` = ``x, y, radius,
    height`` standing on ``z = 0`` (broadcast): side (quadratic) or top cap (plane); inf = miss."""
    ocx, ocy = origin[0] - cyl[..., 0], origin[1] - cyl[..., 1]
    r, h = cyl[..., 2], cyl[..., 3]
    dx, dy, dz = dirs[..., 0], dirs[..., 1], dirs[..., 2]
    a = dx**2 + dy**2
    bh = dx * ocx + dy * ocy  # half of b
    cc = ocx**2 + ocy**2 - r**2
    disc = bh**2 - a * cc
    with np.errstate(invalid="ignore", divide="ignore"):
        t_side = (-bh - np.sqrt(np.maximum(disc, 0.0))) / a
    z = origin[2] + t_side * dz
    side_ok = (disc >= 0) & (a > 0) & (t_side > 0) & (z >= 0) & (z <= h) & (cc > 0)
    t_side = np.where(side_ok, t_side, np.inf)
    t_cap = (h - origin[2]) / _safe(dz)
    px, py = ocx + t_cap * dx, ocy + t_cap * dy
    t_cap = np.where((t_cap > 0) & (px**2 + py**2 <= r**2), t_cap, np.inf)
    return np.minimum(t_side, t_cap)


def _angular_pairs(
    origin: np.ndarray,
    dirs: np.ndarray,
    centre: np.ndarray,
    half_lo: np.ndarray,
    half_hi: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Candidate ``(ray, object)`` pairs: rays whose azimuth lies in each object's angular span.

    An object's span, seen from ``origin``, is ``[az_c + half_lo, az_c + half_hi]`` around the
    azimuth ``az_c`` of ``centre (K, 2)``; spans crossing +-pi are split in two. Rays are sorted by
    azimuth once and each span is a ``searchsorted`` range, so no ray-by-object array is built.
    """
    az = np.arctan2(dirs[:, 1], dirs[:, 0])
    order = np.argsort(az, kind="stable")
    az_sorted = az[order]
    k = centre.shape[0]
    az_c = np.arctan2(centre[:, 1] - origin[1], centre[:, 0] - origin[0])
    start = (az_c + half_lo + np.pi) % (2 * np.pi) - np.pi
    end = start + (half_hi - half_lo)
    wraps = end > np.pi
    lo = np.concatenate([start, np.full(k, -np.pi)])
    hi = np.concatenate([np.minimum(end, np.pi), np.where(wraps, end - 2 * np.pi, -np.pi - 1)])
    a = np.searchsorted(az_sorted, lo, "left")
    b = np.searchsorted(az_sorted, hi, "right")
    m = np.maximum(b - a, 0)
    obj = np.repeat(np.tile(np.arange(k), 2), m)
    first = np.repeat(a, m)
    offset = np.arange(m.sum()) - np.repeat(np.cumsum(m) - m, m)
    return order[first + offset], obj


def cast_rays(
    origin: np.ndarray, dirs: np.ndarray, boxes: np.ndarray, cylinders: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest hit of each ray ``(R, 3)`` from ``origin (3,)``.

    Returns distance ``(R,)`` (inf = none), kind ``(R,)`` (:data:`MISS`, :data:`GROUND`,
    :data:`BOX`, :data:`CYLINDER`) and object index ``(R,)`` within its kind (0 for ground/miss).
    Only rays inside an object's azimuth span are tested against it (exact culling: a ray outside
    the span cannot touch the object's footprint). Rays must not point straight up or down.
    """
    r = dirs.shape[0]
    margin = 1e-4
    ray_ids, ts, kinds, objs = [np.arange(r)], [], [np.full(r, GROUND)], [np.zeros(r, np.int64)]
    with np.errstate(divide="ignore"):
        ts.append(np.where(dirs[:, 2] < 0, -origin[2] / np.minimum(dirs[:, 2], -1e-12), np.inf))
    if boxes.shape[0]:
        c, s = np.cos(boxes[:, 2]), np.sin(boxes[:, 2])
        sx = np.array([1, 1, -1, -1])[None] * boxes[:, 3:4] / 2
        sy = np.array([1, -1, 1, -1])[None] * boxes[:, 4:5] / 2
        cx = boxes[:, 0:1] + sx * c[:, None] - sy * s[:, None]
        cy = boxes[:, 1:2] + sx * s[:, None] + sy * c[:, None]
        az_c = np.arctan2(boxes[:, 1] - origin[1], boxes[:, 0] - origin[0])
        rel = (np.arctan2(cy - origin[1], cx - origin[0]) - az_c[:, None] + np.pi) % (2 * np.pi)
        rel -= np.pi
        lo, hi = rel.min(1) - margin, rel.max(1) + margin
        ri, oi = _angular_pairs(origin, dirs, boxes[:, :2], lo, hi)
        ray_ids.append(ri)
        ts.append(box_distance(origin, dirs[ri], boxes[oi]))
        kinds.append(np.full(ri.size, BOX))
        objs.append(oi)
    if cylinders.shape[0]:
        d = np.hypot(cylinders[:, 0] - origin[0], cylinders[:, 1] - origin[1])
        half = np.where(d > cylinders[:, 2], np.arcsin(np.minimum(cylinders[:, 2] / d, 1.0)), np.pi)
        ri, oi = _angular_pairs(origin, dirs, cylinders[:, :2], -half - margin, half + margin)
        ray_ids.append(ri)
        ts.append(cylinder_distance(origin, dirs[ri], cylinders[oi]))
        kinds.append(np.full(ri.size, CYLINDER))
        objs.append(oi)
    ray_id, t_all = np.concatenate(ray_ids), np.concatenate(ts)
    kind_all, obj_all = np.concatenate(kinds), np.concatenate(objs)
    best = np.full(r, np.inf)
    np.minimum.at(best, ray_id, t_all)
    win = np.isfinite(t_all) & (t_all == best[ray_id])
    kind = np.full(r, MISS)
    obj = np.zeros(r, np.int64)
    kind[ray_id[win]] = kind_all[win]
    obj[ray_id[win]] = obj_all[win]
    return best, kind, obj


def render_sweep(
    spec: LidarSpec,
    sensor_pose: np.ndarray,
    boxes: np.ndarray,
    cylinders: np.ndarray,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """One revolution from the ego pose ``(x, y, heading)``: world points ``(P, 3)`` and hits per
    cylinder ``(C,)`` int32 (counted over the returned points).

    Objects farther than ``max_range`` are culled first. The random draws (azimuth phase, noise,
    dropout) have a fixed size, so the stream stays in step whatever the scene holds.
    """
    origin = np.array([sensor_pose[0], sensor_pose[1], spec.sensor_height], np.float64)
    phase = rng.uniform(0, 2 * np.pi / spec.azimuth_steps)
    dirs = ray_directions(spec, float(sensor_pose[2]), phase)
    r = dirs.shape[0]
    noise = rng.normal(0.0, spec.range_noise, r) if spec.range_noise > 0 else np.zeros(r)
    keep = rng.random(r) >= spec.dropout

    reach = np.hypot(boxes[:, 3], boxes[:, 4]) / 2 if boxes.size else np.zeros(0)
    near_box = np.hypot(boxes[:, 0] - origin[0], boxes[:, 1] - origin[1]) - reach < spec.max_range
    box_idx = np.flatnonzero(near_box)
    near_cyl = (
        np.hypot(cylinders[:, 0] - origin[0], cylinders[:, 1] - origin[1]) < spec.max_range + 1
    )
    cyl_idx = np.flatnonzero(near_cyl)

    t, kind, obj = cast_rays(origin, dirs, boxes[box_idx], cylinders[cyl_idx])
    ok = keep & (t <= spec.max_range)
    t_noisy = t[ok] + noise[ok]
    pts = origin + dirs[ok] * t_noisy[:, None]
    hits = ok & (kind == CYLINDER)
    counts = np.zeros(cylinders.shape[0], np.int32)
    if cyl_idx.size:
        np.add.at(counts, cyl_idx[obj[hits]], 1)
    return pts, counts
