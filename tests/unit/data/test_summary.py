"""The dataset report's counts on hand-made frames, and its picture."""

from __future__ import annotations

import numpy as np
import pytest

from pedpnp.data.summary import format_stats, split_stats
from pedpnp.data.types import BITS, RawFrame
from pedpnp.viz.scene import plot_frame


def _frame(xy, pts, beh):
    n = len(xy)
    boxes = np.zeros((n, 5), np.float32)
    boxes[:, :2] = xy
    boxes[:, 3:] = 0.6
    return RawFrame(
        points=np.zeros((0, 4), np.float32),
        map=np.zeros((2, 8, 8), np.uint8),
        gt_boxes=boxes,
        gt_future=np.zeros((n, 3, 2), np.float32),
        gt_future_valid=np.ones((n, 3), bool),
        gt_num_points=np.asarray(pts, np.int32),
        meta={"grid": [-40.0, 40.0, -40.0, 40.0, 10.0], "map_channels": ["road", "building"]},
        extras={"behaviour": np.asarray(beh, np.uint8), "occluders": np.zeros((0, 7))},
    )


def test_counts_on_a_tiny_split(tmp_path):
    P, C, J, G = BITS["behind_parked"], BITS["crossing"], BITS["jaywalking"], BITS["in_group"]
    a = _frame([[5, 0], [10, 0], [35, 0]], [0, 50, 3], [P, C, 0])
    b = _frame([[1, 1], [2, 2]], [5, 20], [P | G, C | J | G])
    st = split_stats([a, b])
    assert st["frames"] == 2 and st["pedestrians"] == 5
    assert st["pedestrians_per_frame"] == pytest.approx(2.5)
    assert st["zero_points"] == pytest.approx(1 / 5)
    assert st["lt10_points"] == pytest.approx(3 / 5)
    assert st["within_30m_n"] == 4  # (35, 0) is farther
    assert st["lt10_points_within_30m"] == pytest.approx(2 / 4)
    assert st["crossing"] == pytest.approx(2 / 5)
    assert st["jaywalking"] == pytest.approx(1 / 5)
    assert st["in_group"] == pytest.approx(2 / 5)
    assert st["behind_parked_n"] == 2 and st["lt10_behind_parked_within_30m"] == 1.0
    assert st["open_n"] == 2 and st["lt10_open_within_30m"] == 0.0
    assert "2 frames" not in format_stats("train", st) and "[train]" in format_stats("train", st)
    path = plot_frame(a, tmp_path / "f.png")
    assert path.stat().st_size > 1000
