"""Dataset report: what a split holds and how well the sensor sees it.

``python -m pedpnp.simulate report=true`` prints, per split: frames, pedestrians per frame, the
shares of labelled pedestrians with 0 and with fewer than 10 LiDAR points at t0 (overall and within
30 m of the sensor), the shares crossing, jaywalking, in groups, waiting and standing, and the
occlusion check: the share with fewer than 10 points among pedestrians *behind a parked car* versus
*in the open* (and it draws one frame with :func:`pedpnp.viz.scene.plot_frame`).

"Behind" is geometric (computed by the generator, :mod:`pedpnp.data.simtown.generate`): the 2D
segment from the sensor to the pedestrian's centroid at t0 crosses the footprint of a parked car
(bit :data:`~pedpnp.data.types.B_BEHIND_PARKED`); "in the open" means it crosses no car and no
building footprint (other pedestrians may still be in the way). If noise hid pedestrians, both
shares would be alike; a much higher share behind parked cars means the geometry (occlusion) hides
them.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from typing import Any, TextIO

import numpy as np

from pedpnp.data.types import BITS, OCCLUDED, RawFrame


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


def pick_frame(frames: Sequence[RawFrame]) -> RawFrame:
    """An informative frame: the most pedestrians with at least one crossing or occluded one."""

    def score(f: RawFrame) -> float:
        beh = f.extras.get("behaviour", np.zeros(len(f.gt_boxes), np.uint8))
        return len(f.gt_boxes) + 5 * bool((beh & 1).any()) + 3 * bool((f.gt_num_points == 0).any())

    return max(frames, key=score)


def run_report(datamodule: Any, out: TextIO = sys.stdout) -> dict[str, Any]:
    """Print the report of every split of ``datamodule`` (generating missing data first) and
    return the stats per split."""
    datamodule.prepare_data()
    stats = {}
    for split in datamodule.splits:
        frames = datamodule.load(split).frames
        stats[split] = split_stats(frames)
        print(format_stats(split, stats[split]), file=out)
    return stats
