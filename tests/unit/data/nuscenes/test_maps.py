"""nuScenes map rasterisation: the scanline polygon fill and the line drawing."""

from __future__ import annotations

import numpy as np
from matplotlib.path import Path as MplPath

from pedpnp.core.geometry import BEVGrid
from pedpnp.data.nuscenes.maps import rasterize_lines, rasterize_polygons


def test_scanline_matches_matplotlib_point_in_polygon():
    grid = BEVGrid(-10.0, 10.0, -8.0, 8.0, 0.25)
    rng = np.random.default_rng(3)
    ang = np.sort(rng.uniform(0, 2 * np.pi, 23))
    rad = rng.uniform(2.0, 9.0, 23)
    star = np.stack([rad * np.cos(ang) + 1.3, rad * np.sin(ang) - 0.7], 1)  # CCW, non-convex
    hole = np.array([[0.0, 0.0], [0.0, 1.5], [1.5, 1.5], [1.5, 0.0]])  # CW
    edges = np.concatenate([np.concatenate([r, np.roll(r, -1, 0)], 1) for r in (star, hole)], 0)
    got = rasterize_polygons(edges, grid)
    centres = grid.cell_centres().numpy().reshape(-1, 2)
    ref = MplPath(star).contains_points(centres) & ~MplPath(hole).contains_points(centres)
    assert (got.reshape(-1) != ref).sum() == 0
    assert got.sum() > 100
    seg = rasterize_lines(np.array([[-10.0, -7.9, 9.9, 7.9]]), grid)
    assert seg[0, 0] and seg[-1, -1] and seg.sum() >= grid.width
