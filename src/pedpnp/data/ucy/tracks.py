"""Real pedestrian tracks (ETH/UCY format) replayed through SimTown's sensor model (``data=ucy``).

File format: one observation per line, ``frame_id ped_id x y`` separated by tabs or spaces, world
metres, one annotated frame every ``frame_step`` ids (10 for ETH/UCY) = ``dt`` seconds (0.4 s).

Replay. A file is cut into scenes of ``frames_per_scene`` prediction times t0 spaced
``frame_stride`` seconds apart; each t0 has ``history_steps`` annotated steps behind it (8 = 3.2 s,
the literature's observation window) and ``horizon / dt`` ahead (12 = 4.8 s). Per scene, seeded by
``(file, scene)``: a LiDAR sensor (:class:`~pedpnp.data.simtown.SimConfig`'s sensor fields, same ray
caster as SimTown) sits near the middle of the tracks, heading random, parked or creeping at up to
``ego_speed[1]`` m/s (parked with probability ``ego_stop_prob``); ``num_parked_cars`` static boxes
(cars, kiosks, pillars) stand where no track passes within 0.5 m during the scene. Pedestrians are
cylinders (radius 0.3 m, height 1.5-1.9 m per track). Sweeps are taken every ``sweep_dt`` seconds
(positions linearly interpolated between annotations; a track absent at a sweep is not drawn) and
compensated into the t0 ego frame. The map is empty: every channel of
:data:`~pedpnp.data.simtown.MAP_CHANNELS` is zero, so models built for SimTown run unchanged.

Labels: every track annotated at t0 whose centroid is inside the input grid; heading = direction of
motion from the previous annotation to t0 (the observed past only; 0 without a previous one or
without motion); the scene's layout (ego path, parked cars) is placed from the scene's whole window
of annotations; ``gt_future[j]`` is the file's
position at ``t0 + (j + 1) dt`` in the t0 ego frame, invalid where the track is not annotated.
``extras["behaviour"]`` carries bit 32 (``behind_parked``: the sensor-to-centroid segment crosses a
static box), ``extras["track_id"]`` the file's pedestrian id. ``gt_velocity``: the displacement
from the previous annotation (``dt`` earlier) divided by ``dt``, rotated into the t0 ego frame; NaN
where the track is not annotated there.

Default splits (``conf/data/ucy.yaml``, by file, following the leave-Zara03-out habit): train
``crowds_zara01 + crowds_zara02 + students001``, val ``students003``, test ``crowds_zara03``.
"""

from __future__ import annotations

import functools
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pedpnp.core.geometry import boxes_to_ego, world_to_ego, wrap_angle
from pedpnp.core.io import stable_hash
from pedpnp.data.cache import DataFileError, SceneJob, quantise, write_split
from pedpnp.data.lidar import render_sweep
from pedpnp.data.simtown.config import SimConfig
from pedpnp.data.simtown.world import MAP_CHANNELS, segment_hits_boxes
from pedpnp.data.types import B_BEHIND_PARKED, OCC_PARKED, RawFrame

#: Bump when the replay's output changes (invalidates caches); v2: frames carry ``gt_velocity``;
#: v3: the heading label is the backward difference (no future annotation is read).
TRACKS_VERSION = 3
PED_RADIUS = 0.3


_FIX = "; fix or remove that row (nothing was written to the cache)"

#: Seconds per frame id of the ETH/UCY convention (25 fps video annotated every 10 frames = 0.4 s).
SECONDS_PER_FRAME_ID = 0.04
#: The annotation step (frame ids) assumed for a file with a single frame.
DEFAULT_FRAME_STEP = 10.0
#: Largest allowed coordinate magnitude (metres).
MAX_COORD = 1e4
#: Largest allowed span of a file in annotation steps, and of steps x pedestrians (dense arrays).
MAX_STEPS = 10**6
MAX_CELLS = 2 * 10**7


def _read_rows(path: str | os.PathLike[str]) -> tuple[np.ndarray, np.ndarray]:
    """Rows ``(R, 4)`` of an ETH/UCY file and their 1-based line numbers ``(R,)``."""
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:  # missing, unreadable, or not a text file
        raise DataFileError(
            f"{path}: cannot read as an ETH/UCY text file ({type(e).__name__}: {e})"
        ) from e
    rows, lines = [], []
    for i, line in enumerate(text.splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) != 4:
            raise DataFileError(
                f"{path}:{i}: expected 4 fields 'frame ped_id x y', got {len(parts)}: {line!r}"
                f"{_FIX}"
            )
        try:
            vals = [float(p) for p in parts]
        except ValueError as e:
            raise DataFileError(f"{path}:{i}: not a number in {line!r}{_FIX}") from e
        if not np.isfinite(vals).all():
            raise DataFileError(f"{path}:{i}: non-finite value in {line!r}{_FIX}")
        if max(abs(vals[2]), abs(vals[3])) > MAX_COORD:
            raise DataFileError(
                f"{path}:{i}: coordinate out of range in {line!r} (|x|, |y| <= {MAX_COORD:g} m "
                f"allowed){_FIX}"
            )
        rows.append(vals)
        lines.append(i)
    if not rows:
        raise DataFileError(f"{path}: no observations")
    return np.asarray(rows, np.float64), np.asarray(lines, np.int64)


def read_tracks(path: str | os.PathLike[str]) -> np.ndarray:
    """Rows ``(R, 4)`` float64 ``frame_id, ped_id, x, y`` of an ETH/UCY file; blank lines skipped.

    A malformed row (not 4 fields, not numbers, not finite, a coordinate beyond
    :data:`MAX_COORD` m) raises :class:`~pedpnp.data.cache.DataFileError` naming the file and the
    1-based line number; it is raised before anything is written to the cache.
    """
    return _read_rows(path)[0]


def _where(source: str, lines: np.ndarray | None, i: int) -> str:
    """``source:line`` of row ``i`` (``source row i+1`` without line numbers)."""
    return f"{source}:{int(lines[i])}" if lines is not None else f"{source} row {i + 1}"


def track_step(rows: np.ndarray, source: str = "tracks", lines: np.ndarray | None = None) -> float:
    """A file's annotation step in frame ids: the most common positive gap between a pedestrian's
    consecutive rows (ties: the smallest). Duplicate ``(frame, pedestrian)`` rows raise
    :class:`~pedpnp.data.cache.DataFileError` naming both lines."""
    order = np.lexsort((rows[:, 0], rows[:, 1]))
    fid, pid = rows[order, 0], rows[order, 1]
    same = pid[1:] == pid[:-1]
    gaps = np.diff(fid)
    dup = np.flatnonzero(same & (gaps == 0))
    if dup.size:
        a, b = sorted((int(order[dup[0]]), int(order[dup[0] + 1])))
        first = f"line {int(lines[a])}" if lines is not None else f"row {a + 1}"
        raise DataFileError(
            f"{_where(source, lines, b)}: pedestrian {rows[b, 1]:g} at frame {rows[b, 0]:g} "
            f"is already on {first} (one row per frame and pedestrian allowed){_FIX}"
        )
    gaps = gaps[same]
    if gaps.size == 0:  # nobody seen twice: the gaps between the file's frames
        gaps = np.diff(np.unique(rows[:, 0]))
    if gaps.size == 0:
        return DEFAULT_FRAME_STEP
    vals, counts = np.unique(np.round(gaps, 6), return_counts=True)
    return float(vals[int(np.argmax(counts))])


def dense_tracks(
    rows: np.ndarray, source: str = "tracks", lines: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rows ``(R, 4)`` -> positions ``(F, P, 2)``, valid ``(F, P)`` bool and pedestrian ids ``(P,)``
    over the annotated steps ``F`` (first frame id + k :func:`track_step`, missing ones kept).

    A row off that lattice, a duplicate row, or a span beyond :data:`MAX_STEPS` steps (or
    :data:`MAX_CELLS` steps x pedestrians) raises :class:`~pedpnp.data.cache.DataFileError`
    naming ``source:line`` (``lines``: the rows' 1-based line numbers) before anything is
    allocated."""
    step = track_step(rows, source, lines)
    first = float(rows[:, 0].min())
    rel = (rows[:, 0] - first) / step
    off = np.flatnonzero(np.abs(rel - np.round(rel)) > 1e-6)
    if off.size:
        i = int(off[0])
        raise DataFileError(
            f"{_where(source, lines, i)}: frame id {rows[i, 0]:g} is not on the file's step "
            f"{step:g} (frame ids must be {first:g} + k*{step:g}, the most common gap between a "
            f"pedestrian's consecutive rows){_FIX}"
        )
    fi = np.round(rel).astype(np.int64)
    pids, pi = np.unique(rows[:, 1], return_inverse=True)
    f = int(fi.max()) + 1
    if f > MAX_STEPS or f * pids.size > MAX_CELLS:
        i = int(np.argmax(fi))
        raise DataFileError(
            f"{_where(source, lines, i)}: frame id {rows[i, 0]:g} makes the file span {f} steps "
            f"of {step:g} frame ids x {pids.size} pedestrians (at most {MAX_STEPS} steps and "
            f"{MAX_CELLS} steps x pedestrians allowed){_FIX}"
        )
    pos = np.zeros((f, pids.size, 2))
    valid = np.zeros((f, pids.size), bool)
    pos[fi, pi] = rows[:, 2:4]
    valid[fi, pi] = True
    return pos, valid, pids.astype(np.int64)


@dataclass(frozen=True)
class FileTracks:
    """A parsed file: dense tracks, its annotation ``step`` (frame ids) and ``dt`` (seconds)."""

    pos: np.ndarray
    valid: np.ndarray
    pids: np.ndarray
    step: float

    @property
    def dt(self) -> float:
        """Seconds per annotation step (:data:`SECONDS_PER_FRAME_ID` x ``step``)."""
        return round(self.step * SECONDS_PER_FRAME_ID, 9)


def load_tracks(path: str | os.PathLike[str]) -> FileTracks:
    """:func:`read_tracks` + :func:`dense_tracks` of a file, errors naming ``file:line``."""
    rows, lines = _read_rows(path)
    source = str(path)
    step = track_step(rows, source, lines)
    pos, valid, pids = dense_tracks(rows, source, lines)
    return FileTracks(pos, valid, pids, step)


def check_timing(tracks: FileTracks, dt: float, source: str) -> None:
    """ValueError unless the file's annotation step in seconds equals ``dt`` (``data.spec.dt``)."""
    if abs(tracks.dt - dt) > 1e-6:
        raise ValueError(
            f"data.spec.dt={dt!r} must equal the annotation step of {source}: {tracks.step:g} "
            f"frame ids x {SECONDS_PER_FRAME_ID} s = {tracks.dt:g} s"
        )


def check_history(history: Any) -> int:
    """``history_steps`` as an int; ValueError naming ``data.history_steps`` unless >= 1."""
    if isinstance(history, bool) or not isinstance(history, int | float) or history != int(history):
        ok = False
    else:
        ok = int(history) >= 1
    if not ok:
        raise ValueError(
            f"data.history_steps={history!r}: allowed an integer >= 1 (the annotated steps "
            "observed up to and including t0)"
        )
    return int(history)


def _interp(pos: np.ndarray, valid: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
    """Positions ``(P, 2)`` at fractional annotated step ``t`` (linear between two valid
    annotations) and validity ``(P,)``."""
    f = pos.shape[0]
    a = int(np.floor(t + 1e-9))
    w = t - a
    if a < 0 or a >= f:
        return np.zeros((pos.shape[1], 2)), np.zeros(pos.shape[1], bool)
    if w < 1e-9 or a + 1 >= f:
        return pos[a], valid[a] & (w < 1e-9)
    return (1 - w) * pos[a] + w * pos[a + 1], valid[a] & valid[a + 1]


def scene_t0s(num_annotated: int, cfg: SimConfig, dt: float, history: int) -> np.ndarray:
    """``(S, F)`` annotated-step indices of each scene's t0s (scenes tile the file)."""
    history = check_history(history)
    per = round(cfg.frame_stride / dt)
    steps = round(cfg.horizon / cfg.dt)
    first, last = history - 1, num_annotated - 1 - steps
    span = cfg.frames_per_scene * per
    if last < first:
        return np.zeros((0, cfg.frames_per_scene), np.int64)
    n = (last - first) // span + 1
    t0 = first + np.arange(n)[:, None] * span + np.arange(cfg.frames_per_scene)[None] * per
    return t0[(t0 <= last).all(1)]


@dataclass
class _EgoPath:
    """The sensor's straight path: ``speed`` m/s along ``heading`` from ``start`` at step
    ``t_first`` (annotated steps of ``dt`` seconds)."""

    start: np.ndarray
    heading: float
    speed: float
    t_first: float
    dt: float

    def at(self, t: float) -> np.ndarray:
        """Pose ``(x, y, yaw)`` at fractional annotated step ``t``."""
        d = self.speed * (t - self.t_first) * self.dt
        x0, y0, h = self.start[0], self.start[1], self.heading
        return np.array([x0 + d * np.cos(h), y0 + d * np.sin(h), h])


def _seen_positions(
    pos: np.ndarray, valid: np.ndarray, t0s: np.ndarray, sw: float, num_sweeps: int, n_steps: int
) -> tuple[np.ndarray, np.ndarray]:
    """Annotated positions ``(Q, 2)`` in the scene's window of steps (first sweep to last
    future, 1 step of margin) and their mean (the origin if there are none)."""
    lo, hi = int(t0s.min() - (num_sweeps - 1) * sw) - 1, int(t0s.max() + n_steps) + 1
    window = slice(max(lo, 0), min(hi + 1, pos.shape[0]))
    seen = pos[window][valid[window]]
    centre = seen.mean(0) if seen.size else np.zeros(2)
    return seen, centre


def _place_ego(
    rng: np.random.Generator,
    centre: np.ndarray,
    seen: np.ndarray,
    t_first: float,
    cfg: SimConfig,
    dt: float,
) -> _EgoPath:
    """Ego: 4-12 m from the middle of the tracks where no track passes within 2.5 m, facing the
    middle (+-45 deg), parked or creeping."""
    ang = rng.uniform(-np.pi, np.pi, 32)
    rad = rng.uniform(4.0, 12.0, 32)
    cands = centre + np.stack([rad * np.cos(ang), rad * np.sin(ang)], -1)
    if seen.size:
        clear = np.sqrt(((cands[:, None] - seen[None]) ** 2).sum(-1)).min(1)
        pick = int(np.argmax(clear > 2.5)) if (clear > 2.5).any() else int(np.argmax(clear))
    else:
        pick = 0
    start = cands[pick]
    to_mid = centre - start
    heading = float(np.arctan2(to_mid[1], to_mid[0]) + rng.uniform(-np.pi / 4, np.pi / 4))
    speed = 0.0 if rng.random() < cfg.ego_stop_prob else float(rng.uniform(*cfg.ego_speed))
    return _EgoPath(start, heading, speed, t_first, dt)


def _static_boxes(
    rng: np.random.Generator,
    centre: np.ndarray,
    seen: np.ndarray,
    path: np.ndarray,
    k: int,
) -> np.ndarray:
    """Up to ``k`` static occluders ``(B, 6)`` where no track passes (inflated by 0.5 m), and not
    on the sensor's ``path (2, 2)``."""
    cand = np.stack(
        [
            centre[0] + rng.uniform(-12, 12, 8 * k + 1),
            centre[1] + rng.uniform(-12, 12, 8 * k + 1),
            rng.uniform(-np.pi, np.pi, 8 * k + 1),
            rng.uniform(1.0, 4.8, 8 * k + 1),
            rng.uniform(0.6, 1.9, 8 * k + 1),
            rng.uniform(1.0, 1.7, 8 * k + 1),
        ],
        -1,
    )
    grown = cand.copy()
    grown[:, 3:5] += 1.0
    keep_out = np.concatenate([seen.reshape(-1, 2), path], 0)  # (Q, 2)
    c, s = np.cos(grown[:, 2]), np.sin(grown[:, 2])
    d = keep_out[:, None, :] - grown[None, :, :2]
    lx = d[..., 0] * c + d[..., 1] * s
    ly = -d[..., 0] * s + d[..., 1] * c
    blocked = ((np.abs(lx) <= grown[:, 3] / 2) & (np.abs(ly) <= grown[:, 4] / 2)).any(0)
    return cand[~blocked][:k]


@dataclass
class _Replay:
    """What every frame of a replayed scene shares: the tracks, the sensor and its sweeps."""

    pos: np.ndarray
    valid: np.ndarray
    pids: np.ndarray
    cfg: SimConfig
    dt: float
    sw: float  # sweep spacing in annotated steps
    n_steps: int
    ego: _EgoPath
    boxes: np.ndarray
    sweeps: dict[float, tuple[np.ndarray, np.ndarray]]


def _render_sweeps(
    rp: _Replay, t0s: np.ndarray, height: np.ndarray, rng: np.random.Generator
) -> None:
    """Ray-cast each sweep time of the scene once into ``rp.sweeps`` (world points, per-track
    point counts), shared by every frame that uses it."""
    cfg, spec = rp.cfg, rp.cfg.lidar
    sweep_times = np.unique(
        np.round((t0s[:, None] - np.arange(cfg.num_sweeps)[None] * rp.sw) * 1e6) / 1e6
    )
    for t in sweep_times:
        xy, ok = _interp(rp.pos, rp.valid, float(t))
        idx = np.flatnonzero(ok)
        cyl = np.concatenate(
            [xy[idx], np.full((idx.size, 1), PED_RADIUS), height[idx, None]], 1
        ).reshape(-1, 4)
        pts, cnt = render_sweep(spec, rp.ego.at(float(t)), rp.boxes, cyl, rng)
        counts = np.zeros(rp.pids.size, np.int32)
        counts[idx] = cnt
        rp.sweeps[round(float(t), 6)] = (pts, counts)


def _frame_points(rp: _Replay, s0: int, e0: np.ndarray) -> np.ndarray:
    """The frame's points ``(P, 4)``: its sweeps in the t0 ego frame, inside the grid, snapped."""
    grid = rp.cfg.grid
    parts = []
    for j in range(rp.cfg.num_sweeps):
        pw = rp.sweeps[round(float(s0 - j * rp.sw), 6)][0]
        xy = world_to_ego(pw[:, :2], e0)
        inside = grid.contains(xy)
        parts.append(
            np.concatenate([xy[inside], pw[inside, 2:3], np.full((inside.sum(), 1), j)], 1)
        )
    raw = np.concatenate(parts, 0)
    points = np.empty(raw.shape, np.float32)
    points[:, :3] = quantise(raw[:, :3])
    points[:, 3] = raw[:, 3]
    return points[grid.contains(points[:, :2])]


def _track_labels(
    rp: _Replay, s0: int, e0: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Labels at step ``s0``: track indices ``(N,)``, boxes ``(N, 5)``, futures ``(T, N, 2)``
    in the ego frame (an invalid step repeats the last valid position) and validity ``(T, N)``."""
    pos, valid, n_steps = rp.pos, rp.valid, rp.n_steps
    xy0 = world_to_ego(pos[s0], e0)
    lab = np.flatnonzero(valid[s0] & rp.cfg.grid.contains(xy0))
    # heading: from the previous annotation to this one (the observed past only, as SimTown's
    # label and gt_velocity); 0 where there is no previous one or no motion
    prv = np.where(valid[max(s0 - 1, 0), lab], pos[max(s0 - 1, 0), lab].T, pos[s0, lab].T).T
    d = pos[s0, lab] - prv
    head = np.where(np.hypot(d[:, 0], d[:, 1]) > 1e-6, np.arctan2(d[:, 1], d[:, 0]), 0.0)
    steps = s0 + 1 + np.arange(n_steps)
    inb = steps < len(pos)
    fut_w = pos[np.minimum(steps, len(pos) - 1)][:, lab]  # (T, N, 2)
    fv = valid[np.minimum(steps, len(pos) - 1)][:, lab] & inb[:, None]
    # an invalid step repeats the last valid position (as SimTown does after a despawn)
    last = np.repeat(pos[s0, lab][None], n_steps, 0)
    for j in range(n_steps):  # T steps, vectorised over pedestrians
        last[j] = np.where(fv[j][:, None], fut_w[j], last[j - 1] if j else pos[s0, lab])
    fut = world_to_ego(last, e0)
    size = np.full(lab.size, 2 * PED_RADIUS)
    gt_boxes = np.stack(
        [xy0[lab, 0], xy0[lab, 1], wrap_angle(head - e0[2]), size, size], -1
    ).reshape(-1, 5)
    return lab, gt_boxes, fut, fv


def _velocity(rp: _Replay, s0: int, lab: np.ndarray, e0: np.ndarray) -> np.ndarray:
    """``(N, 2)`` float32 velocities (m/s) of tracks ``lab`` at annotated step ``s0`` in the ego
    frame of pose ``e0``, from the previous annotation; NaN where there is none."""
    if s0 < 1:
        return np.full((lab.size, 2), np.nan, np.float32)
    now, before = world_to_ego(rp.pos[s0, lab], e0), world_to_ego(rp.pos[s0 - 1, lab], e0)
    v = (now - before) / rp.dt
    v[~rp.valid[s0 - 1, lab]] = np.nan
    return v.astype(np.float32).reshape(-1, 2)


def _replay_frame(rp: _Replay, s0: int, scene_id: int, source: str) -> RawFrame:
    """The frame at annotated step ``s0`` (not yet validated)."""
    grid = rp.cfg.grid
    e0 = rp.ego.at(float(s0))
    points = _frame_points(rp, s0, e0)
    lab, gt_boxes, fut, fv = _track_labels(rp, s0, e0)
    hit = segment_hits_boxes(e0[:2], rp.pos[s0, lab], rp.boxes).any(1)
    occ = np.concatenate([rp.boxes, np.full((len(rp.boxes), 1), OCC_PARKED)], 1).reshape(-1, 7)
    occ[:, :6] = boxes_to_ego(occ[:, :6], e0)
    return RawFrame(
        gt_velocity=_velocity(rp, s0, lab, e0),
        points=points,
        map=np.zeros((len(MAP_CHANNELS), *grid.shape), np.uint8),
        gt_boxes=gt_boxes.astype(np.float32),
        gt_future=np.ascontiguousarray(fut.transpose(1, 0, 2), np.float32),
        gt_future_valid=np.ascontiguousarray(fv.T, bool),
        gt_num_points=rp.sweeps[round(float(s0), 6)][1][lab].astype(np.int32),
        meta={
            "scene_id": int(scene_id),
            "t0": round(float(s0) * rp.dt, 6),
            "t0_step": int(s0),
            "dataset": "ucy",
            "source": source,
            "map_channels": list(MAP_CHANNELS),
            "grid": [grid.x_min, grid.x_max, grid.y_min, grid.y_max, grid.resolution],
            "ego_pose_world": [float(v) for v in e0],
        },
        extras={
            "behaviour": np.where(hit, B_BEHIND_PARKED, 0).astype(np.uint8),
            "track_id": rp.pids[lab].astype(np.int32),
            "occluders": occ.astype(np.float32),
        },
    )


def replay_scene(
    pos: np.ndarray,
    valid: np.ndarray,
    pids: np.ndarray,
    t0s: np.ndarray,
    cfg: SimConfig,
    dt: float,
    seed: int,
    scene_id: int = 0,
    source: str = "ucy",
) -> list[RawFrame]:
    """The frames at annotated steps ``t0s (F,)`` of one file's tracks (see the module docstring)."""
    rng = np.random.default_rng(seed)
    n_steps = round(cfg.horizon / cfg.dt)
    if abs(cfg.dt - dt) > 1e-9:
        raise ValueError(f"{source}: sim.dt={cfg.dt} must equal the annotation step {dt} s")
    sw = cfg.sweep_dt / dt  # sweep spacing in annotated steps
    seen, centre = _seen_positions(pos, valid, t0s, sw, cfg.num_sweeps, n_steps)
    height = np.random.default_rng([seed, 1]).uniform(1.5, 1.9, pids.size)
    t_first = float(t0s[0] - (cfg.num_sweeps - 1) * sw)
    ego = _place_ego(rng, centre, seen, t_first, cfg, dt)
    path = np.stack([ego.at(t)[:2] for t in (t_first, float(t0s[-1]))])
    boxes = _static_boxes(rng, centre, seen, path, int(cfg.num_parked_cars))
    rp = _Replay(pos, valid, pids, cfg, dt, sw, n_steps, ego, boxes, {})
    _render_sweeps(rp, t0s, height, rng)
    frames = []
    for f, s0 in enumerate(t0s):
        frame = _replay_frame(rp, s0, scene_id, source)
        frame.validate(f"{source} scene {scene_id} frame {f}")
        frames.append(frame)
    return frames


def tracks_config_hash(cfg: SimConfig, files: dict[str, list[str]], digests: dict[str, str]) -> str:
    """Short sha256 of the sensor config, the split files and their contents."""
    return stable_hash(
        {"config": asdict(cfg), "files": files, "sha": digests, "version": TRACKS_VERSION}
    )


@functools.lru_cache(maxsize=4)
def _file_tracks(path: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`dense_tracks` of a file, parsed once per process for its consecutive scenes."""
    tr = load_tracks(path)
    return tr.pos, tr.valid, tr.pids


def replay_file_scene(
    path: str, t0s: np.ndarray, cfg: dict[str, Any], dt: float, seed: list[int], scene_id: int
) -> list[RawFrame]:
    """:func:`replay_scene` of the tracks in file ``path`` with a flat config dict (a picklable
    worker job)."""
    pos, valid, pids = _file_tracks(path)
    return replay_scene(
        pos, valid, pids, t0s, SimConfig(**cfg), dt, seed=seed, scene_id=scene_id,
        source=Path(path).name,
    )  # fmt: skip


def write_track_split(
    cfg: SimConfig,
    root: Path,
    split: str,
    files: list[Path],
    history: int,
    dt: float = 0.4,
    max_scenes: int | None = None,
    progress: bool = True,
    workers: int = 1,
) -> Path:
    """Replay ``files`` into ``root/split/scene_XXXXXX.npz`` (scenes numbered across the files in
    order, at most ``max_scenes``) with a manifest (:func:`pedpnp.data.cache.write_split`: existing
    scene files are kept). Every file is parsed first, so a malformed row stops the run before
    anything is written; so does a file whose annotation step is not ``dt`` = ``cfg.dt`` seconds
    (ValueError, :func:`check_timing`)."""
    if abs(cfg.dt - dt) > 1e-9:
        raise ValueError(f"data.spec.dt={cfg.dt!r} must equal the replay step dt={dt!r}")
    cfg_dict = asdict(cfg)
    jobs = []
    for fi, path in enumerate(files):
        tracks = load_tracks(path)
        check_timing(tracks, dt, str(path))
        for si, t0s in enumerate(scene_t0s(tracks.pos.shape[0], cfg, dt, history)):
            num = len(jobs)
            args = (str(path), t0s, cfg_dict, dt, [fi, si, TRACKS_VERSION], num)
            jobs.append(SceneJob(f"scene_{num:06d}.npz", replay_file_scene, args))
    if max_scenes is not None:
        jobs = jobs[: max(int(max_scenes), 0)]
    header = {
        "dataset": "ucy",
        "version": TRACKS_VERSION,
        "config": cfg_dict,
        "sources": [str(Path(p).name) for p in files],
        "split": split,
        "map_channels": list(MAP_CHANNELS),
    }
    return write_split(
        Path(root) / split, jobs, header, workers=workers, progress=progress, desc=f"ucy {split}"
    )
