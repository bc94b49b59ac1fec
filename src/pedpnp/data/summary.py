"""Dataset report: what a split holds and how well the sensor sees it, plus a BEV picture of a frame.

``python -m pedpnp.simulate report=true`` (or ``python -m pedpnp.data.summary``, same overrides)
prints, per split: frames, pedestrians per frame, the shares of labelled pedestrians with 0 and with
fewer than 10 LiDAR points at t0 (overall and within 30 m of the sensor), the shares crossing,
jaywalking, in groups, waiting and standing, and the occlusion check: the share with fewer than 10
points among pedestrians *behind a parked car* versus *in the open*.

"Behind" is geometric (computed by the generator, :mod:`pedpnp.data.simtown.generate`): the 2D segment
from the sensor to the pedestrian's centroid at t0 crosses the footprint of a parked car (bit
``B_BEHIND_PARKED``); "in the open" means it crosses no car and no building footprint (other
pedestrians may still be in the way). If noise hid pedestrians, both shares would be alike; a much
higher share behind parked cars means the geometry (occlusion) hides them.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pedpnp.data.types import RawFrame

#: Behaviour bits (mirrors :mod:`pedpnp.data.simtown.agents` and :mod:`pedpnp.data.simtown.generate`).
BITS = {
    "crossing": 1,
    "jaywalking": 2,
    "in_group": 4,
    "waiting": 8,
    "standing": 16,
    "behind_parked": 32,
    "behind_moving": 64,
    "behind_building": 128,
}
OCCLUDED = BITS["behind_parked"] | BITS["behind_moving"] | BITS["behind_building"]


def split_stats(frames: Sequence[RawFrame], near: float = 30.0, few: int = 10) -> dict[str, Any]:
    """Counts and shares over the labelled pedestrians of ``frames`` (see the module docstring).

    Shares are fractions in [0, 1] (NaN where nothing is counted); ``*_n`` are counts.
    """
    frames = list(frames)
    if not frames:
        return {"frames": 0, "pedestrians": 0}
    pts = np.concatenate([f.gt_num_points for f in frames]).astype(np.int64)
    xy = np.concatenate([f.gt_boxes[:, :2] for f in frames]).astype(np.float64)
    beh = np.concatenate(
        [f.extras.get("behaviour", np.zeros(len(f.gt_boxes), np.uint8)) for f in frames]
    ).astype(np.int64)
    dist = np.hypot(xy[:, 0], xy[:, 1])
    close = dist < near

    def share(mask: np.ndarray, of: np.ndarray | None = None) -> float:
        of = np.ones_like(mask) if of is None else of
        return float(mask[of].mean()) if of.any() else float("nan")

    behind = (beh & BITS["behind_parked"]) > 0
    open_ = (beh & OCCLUDED) == 0
    out: dict[str, Any] = {
        "frames": len(frames),
        "pedestrians": int(pts.size),
        "pedestrians_per_frame": pts.size / len(frames),
        "zero_points": share(pts == 0),
        f"lt{few}_points": share(pts < few),
        f"zero_points_within_{near:g}m": share(pts == 0, close),
        f"lt{few}_points_within_{near:g}m": share(pts < few, close),
        f"within_{near:g}m_n": int(close.sum()),
    }
    for name in ("crossing", "jaywalking", "in_group", "waiting", "standing"):
        out[name] = share((beh & BITS[name]) > 0)
    out["behind_parked_n"] = int((behind & close).sum())
    out["open_n"] = int((open_ & close).sum())
    out[f"lt{few}_behind_parked_within_{near:g}m"] = share(pts < few, behind & close)
    out[f"lt{few}_open_within_{near:g}m"] = share(pts < few, open_ & close)
    return out


def format_stats(split: str, st: dict[str, Any]) -> str:
    """A few human-readable lines for one split's :func:`split_stats`."""
    if not st.get("pedestrians"):
        return f"[{split}] frames {st.get('frames', 0)}, no labelled pedestrians"

    def pc(v: float) -> str:
        return "n/a" if v != v else f"{100 * v:.1f} %"

    return "\n".join(
        [
            f"[{split}] frames {st['frames']}, pedestrians {st['pedestrians']} "
            f"({st['pedestrians_per_frame']:.1f} per frame)",
            f"  LiDAR points at t0: 0 pts {pc(st['zero_points'])}, <10 pts {pc(st['lt10_points'])}; "
            f"within 30 m (n={st['within_30m_n']}): 0 pts {pc(st['zero_points_within_30m'])}, "
            f"<10 pts {pc(st['lt10_points_within_30m'])}",
            f"  behaviour: crossing {pc(st['crossing'])}, jaywalking {pc(st['jaywalking'])}, "
            f"in groups {pc(st['in_group'])}, waiting {pc(st['waiting'])}, "
            f"standing {pc(st['standing'])}",
            f"  occlusion (within 30 m): <10 pts behind a parked car "
            f"{pc(st['lt10_behind_parked_within_30m'])} (n={st['behind_parked_n']}) vs in the open "
            f"{pc(st['lt10_open_within_30m'])} (n={st['open_n']})",
        ]
    )


def _box_corners(b: np.ndarray) -> np.ndarray:
    """Footprint corners ``(K, 4, 2)`` of boxes ``(K, >=5)`` cx, cy, heading, length, width."""
    c, s = np.cos(b[:, 2]), np.sin(b[:, 2])
    lx = np.array([1, 1, -1, -1])[None] * b[:, 3:4] / 2
    ly = np.array([1, -1, -1, 1])[None] * b[:, 4:5] / 2
    return np.stack([b[:, 0:1] + lx * c[:, None] - ly * s[:, None],
                     b[:, 1:2] + lx * s[:, None] + ly * c[:, None]], -1)  # fmt: skip


def plot_frame(frame: RawFrame, path: str | Path, few: int = 10) -> Path:
    """Write a BEV PNG of ``frame`` (ego frame, x right, y up) to ``path`` and return it.

    Shows the map (a colour per channel), the LiDAR points (t0 sweep dark, older sweeps light), the
    occluders (parked cars grey, moving cars blue), and every labelled pedestrian as a circle
    coloured by its t0 point count (green >= ``few``, orange 1..few-1, red 0) with its future as a
    line; crossers are marked ``x``, jaywalkers ``J``, group members joined to nothing but ringed.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon

    g = frame.meta.get("grid")
    x0, x1, y0, y1 = g[:4] if g else (-20, 20, -20, 20)
    names = frame.meta.get("map_channels", [])
    colours = {
        "road": (0.80, 0.80, 0.80),
        "driving_lane": (0.72, 0.72, 0.74),
        "parking": (0.78, 0.74, 0.66),
        "driveway": (0.85, 0.75, 0.55),
        "sidewalk": (0.93, 0.90, 0.80),
        "crosswalk": (1.0, 1.0, 1.0),
        "intersection": (0.68, 0.68, 0.72),
        "signal_green": (0.55, 0.90, 0.55),
        "signal_red": (0.95, 0.60, 0.60),
        "building": (0.55, 0.45, 0.40),
        "lane_divider": (0.95, 0.85, 0.2),
        "lane_boundary": (1.0, 1.0, 1.0),
        "stop_line": (1.0, 1.0, 1.0),
    }
    h, w = frame.map.shape[1:] if frame.map.ndim == 3 else (1, 1)
    img = np.ones((h, w, 3)) * 0.97
    for i, name in enumerate(names):  # later channels paint over earlier ones
        if name in colours and i < frame.map.shape[0]:
            img[frame.map[i] > 0] = colours[name]
    fig, ax = plt.subplots(figsize=(9, 9), dpi=110)
    ax.imshow(img, origin="lower", extent=(x0, x1, y0, y1), interpolation="nearest")
    p = frame.points
    old = p[p[:, 3] > 0]
    now = p[p[:, 3] == 0]
    ax.scatter(old[:, 0], old[:, 1], s=0.15, c="#7fa7c9", linewidths=0)
    ax.scatter(now[:, 0], now[:, 1], s=0.4, c=np.clip(now[:, 2], 0, 2.5), cmap="viridis",
               linewidths=0)  # fmt: skip
    occ = frame.extras.get("occluders", np.zeros((0, 7)))
    for corners, kind in zip(_box_corners(occ), occ[:, 6], strict=True):
        face = "#9a9a9a" if kind == 1 else "#4a7fd0"
        ax.add_patch(Polygon(corners, closed=True, fc=face, ec="k", lw=0.6, alpha=0.85))
    if frame.meta.get("dataset") == "simtown":  # the ego car; elsewhere just the sensor
        ego = _box_corners(np.array([[0.0, 0.0, 0.0, 4.6, 1.9]]))[0]
        ax.add_patch(Polygon(ego, fc="#222", ec="k"))
    else:
        ax.plot([0], [0], "k^", ms=9)
    beh = frame.extras.get("behaviour", np.zeros(len(frame.gt_boxes), np.uint8))
    for i, box in enumerate(frame.gt_boxes):
        n = int(frame.gt_num_points[i])
        col = "#1a9641" if n >= few else ("#fdae61" if n > 0 else "#d7191c")
        fut = frame.gt_future[i][frame.gt_future_valid[i]]
        line = np.concatenate([box[None, :2], fut], 0)
        ax.plot(line[:, 0], line[:, 1], "-", color=col, lw=1.2, alpha=0.9)
        ax.plot(fut[:, 0], fut[:, 1], ".", color=col, ms=2.5)
        ring = "k" if beh[i] & BITS["in_group"] else col
        ax.add_patch(plt.Circle(box[:2], box[3] / 2, fc=col, ec=ring, lw=1.0))
        tag = "J" if beh[i] & BITS["jaywalking"] else ("x" if beh[i] & BITS["crossing"] else "")
        tag += "w" if beh[i] & BITS["waiting"] else ""
        if tag:
            ax.text(box[0] + 0.4, box[1] + 0.4, tag, fontsize=7, color="k")
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_xlabel("x forward (m)")
    ax.set_ylabel("y left (m)")
    seen = int((frame.gt_num_points >= few).sum())
    ax.set_title(
        f"{frame.meta.get('dataset', '?')} scene {frame.meta.get('scene_id')} t0="
        f"{frame.meta.get('t0')} s: {len(frame.gt_boxes)} pedestrians, {seen} with >= {few} pts "
        f"(green), 1-{few - 1} orange, 0 red; lines = future; x crossing, J jaywalking, w waiting, "
        "black ring = group; grey parked / blue moving cars",
        fontsize=7,
        wrap=True,
    )
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)
    return path


def pick_frame(frames: Sequence[RawFrame]) -> RawFrame:
    """An informative frame: the most pedestrians with at least one crossing or occluded one."""

    def score(f: RawFrame) -> float:
        beh = f.extras.get("behaviour", np.zeros(len(f.gt_boxes), np.uint8))
        return len(f.gt_boxes) + 5 * bool((beh & 1).any()) + 3 * bool((f.gt_num_points == 0).any())

    return max(frames, key=score)


def run_report(datamodule: Any, png: str | Path | None = None, out=sys.stdout) -> dict[str, Any]:
    """Print the report of every split of ``datamodule`` (generating missing data first) and write
    the BEV picture of one frame of the first split to ``png`` (if given). Returns the stats."""
    datamodule.prepare_data()
    stats = {}
    for split in datamodule.splits:
        frames = datamodule.load(split).frames
        stats[split] = split_stats(frames)
        print(format_stats(split, stats[split]), file=out)
    if png is not None:
        first = next(iter(datamodule.splits))
        path = plot_frame(pick_frame(datamodule.load(first).frames), png)
        print(f"BEV picture of one {first} frame: {path.resolve()}", file=out)
    return stats


def main() -> None:
    """``python -m pedpnp.data.summary [hydra overrides]``: the same as ``pedpnp.simulate report=true``."""
    from pedpnp.cli.simulate import main as sim_main

    sys.argv = [sys.argv[0], *sys.argv[1:], "report=true"]
    sim_main()


if __name__ == "__main__":
    main()
