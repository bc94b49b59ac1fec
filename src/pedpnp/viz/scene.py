"""A BEV picture of one :class:`~pedpnp.data.types.RawFrame`: map, LiDAR, occluders, labels."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from pedpnp.core.geometry import box_corners
from pedpnp.data.types import BITS, OCC_PARKED, RawFrame

#: RGB of the map channels drawn (later channels paint over earlier ones).
MAP_COLOURS = {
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


def _map_image(frame: RawFrame) -> np.ndarray:
    """``(H, W, 3)`` RGB of the frame's map channels on a light grey background."""
    names = frame.meta.get("map_channels", [])
    h, w = frame.map.shape[1:] if frame.map.ndim == 3 else (1, 1)
    img = np.ones((h, w, 3)) * 0.97
    for i, name in enumerate(names):  # later channels paint over earlier ones
        if name in MAP_COLOURS and i < frame.map.shape[0]:
            img[frame.map[i] > 0] = MAP_COLOURS[name]
    return img


def _draw_scene(ax: Any, frame: RawFrame) -> None:
    """LiDAR points (t0 sweep by height, older sweeps light), occluders and the ego."""
    from matplotlib.patches import Polygon

    p = frame.points
    old = p[p[:, 3] > 0]
    now = p[p[:, 3] == 0]
    ax.scatter(old[:, 0], old[:, 1], s=0.15, c="#7fa7c9", linewidths=0)
    ax.scatter(now[:, 0], now[:, 1], s=0.4, c=np.clip(now[:, 2], 0, 2.5), cmap="viridis",
               linewidths=0)  # fmt: skip
    occ = frame.extras.get("occluders", np.zeros((0, 7)))
    for corners, kind in zip(box_corners(occ), occ[:, 6], strict=True):
        face = "#9a9a9a" if kind == OCC_PARKED else "#4a7fd0"
        ax.add_patch(Polygon(corners, closed=True, fc=face, ec="k", lw=0.6, alpha=0.85))
    if frame.meta.get("dataset") == "simtown":  # the ego car; elsewhere just the sensor
        ego = box_corners(np.array([[0.0, 0.0, 0.0, 4.6, 1.9]]))[0]
        ax.add_patch(Polygon(ego, fc="#222", ec="k"))
    else:
        ax.plot([0], [0], "k^", ms=9)


def _draw_pedestrians(ax: Any, frame: RawFrame, few: int) -> None:
    """Each labelled pedestrian: a circle coloured by point count, its future, behaviour tags."""
    import matplotlib.pyplot as plt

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


def _finish_axes(ax: Any, frame: RawFrame, few: int, extent: tuple[float, ...]) -> None:
    """Limits, axis labels and the title (counts and legend)."""
    x0, x1, y0, y1 = extent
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

    g = frame.meta.get("grid")
    x0, x1, y0, y1 = g[:4] if g else (-20, 20, -20, 20)
    img = _map_image(frame)
    fig, ax = plt.subplots(figsize=(9, 9), dpi=110)
    ax.imshow(img, origin="lower", extent=(x0, x1, y0, y1), interpolation="nearest")
    _draw_scene(ax, frame)
    _draw_pedestrians(ax, frame, few)
    _finish_axes(ax, frame, few, (x0, x1, y0, y1))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)
    return path
