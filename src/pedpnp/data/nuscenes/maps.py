"""nuScenes map expansion (v1.3) rasterised in the ego frame.

Map. :data:`MAP_CHANNELS` are binary rasters of the map expansion in the t0 ego frame: polygon
layers filled by a vectorised scanline (winding rule, holes cut out, every cell whose centre lies
inside), line layers (dividers, traffic lights) drawn one cell wide. When the location's map file
is absent, a warning names the missing file and the channels stay zero.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pedpnp.core.geometry import BEVGrid, Rigid

from .tables import NuScenesError

#: Map raster channels, in order (recorded in every frame's ``meta["map_channels"]``).
MAP_CHANNELS = (
    "drivable_area",
    "road_segment",
    "intersection",  # road_segment with is_intersection
    "road_block",
    "lane",
    "lane_connector",
    "ped_crossing",
    "walkway",
    "stop_line",
    "carpark_area",
    "road_divider",
    "lane_divider",
    "traffic_light",
)
_LINE_LAYERS = ("road_divider", "lane_divider", "traffic_light")


def rasterize_polygons(edges: np.ndarray, grid: BEVGrid) -> np.ndarray:
    """Fill polygons given as directed edges ``(E, 4)`` ``x_a, y_a, x_b, y_b`` (metres, the grid's
    frame) into an ``(H, W)`` bool mask: a cell is set when the winding number at its centre is
    non-zero. With exteriors counter-clockwise and holes clockwise this is the union of the
    polygons minus their holes. One vectorised scanline over every (edge, row) crossing.
    """
    h, w = grid.shape
    if edges.shape[0] == 0:
        return np.zeros((h, w), bool)
    xa, ya, xb, yb = edges.T
    lo, hi = np.minimum(ya, yb), np.maximum(ya, yb)
    # rows whose centre y_c satisfies lo <= y_c < hi (half-open: a vertex is counted once)
    r0 = np.clip(np.ceil((lo - grid.y_min) / grid.resolution - 0.5), 0, h).astype(np.int64)
    r1 = np.clip(np.ceil((hi - grid.y_min) / grid.resolution - 0.5), 0, h).astype(np.int64)
    n = np.maximum(r1 - r0, 0)
    e = np.repeat(np.arange(edges.shape[0]), n)
    rows = r0[e] + np.arange(e.size) - np.repeat(np.cumsum(n) - n, n)
    yc = grid.y_min + (rows + 0.5) * grid.resolution
    xc = xa[e] + (yc - ya[e]) * (xb[e] - xa[e]) / (yb[e] - ya[e])
    # the ray from a cell centre to +x crosses the edge when the centre lies left of x_c:
    # upward edges add +1, downward -1, to cells 0 .. ends-1 of the row
    ends = np.clip(np.ceil((xc - grid.x_min) / grid.resolution - 0.5), 0, w).astype(np.int64)
    sign = np.where(yb[e] > ya[e], 1.0, -1.0)
    diff = np.bincount(rows * (w + 1), sign, h * (w + 1))
    diff -= np.bincount(rows * (w + 1) + ends, sign, h * (w + 1))
    winding = np.cumsum(diff.reshape(h, w + 1), 1)[:, :w]
    return np.abs(winding) > 0.5


def rasterize_lines(segments: np.ndarray, grid: BEVGrid) -> np.ndarray:
    """Mark every cell that segments ``(S, 4)`` ``x_a, y_a, x_b, y_b`` (metres, the grid's frame)
    pass through, sampled every half cell: an ``(H, W)`` bool mask."""
    h, w = grid.shape
    out = np.zeros((h, w), bool)
    if segments.shape[0] == 0:
        return out
    a, b = segments[:, :2], segments[:, 2:]
    n = np.ceil(np.linalg.norm(b - a, axis=1) / (0.5 * grid.resolution)).astype(np.int64) + 1
    s = np.repeat(np.arange(segments.shape[0]), n)
    k = np.arange(s.size) - np.repeat(np.cumsum(n) - n, n)
    f = (k / np.maximum(n[s] - 1, 1))[:, None]
    rc = grid.pixel_index(a[s] + f * (b[s] - a[s]))
    ok = (rc[:, 0] >= 0) & (rc[:, 0] < h) & (rc[:, 1] >= 0) & (rc[:, 1] < w)
    out[rc[ok, 0], rc[ok, 1]] = True
    return out


@dataclass
class _PolygonLayer:
    edges: np.ndarray  # (E, 4) global, exteriors CCW, holes CW
    edge_polygon: np.ndarray  # (E,) polygon index
    bbox: np.ndarray  # (K, 4) x_min, y_min, x_max, y_max per polygon


class MapExpansion:
    """The geometry of one ``maps/expansion/<location>.json`` (global metres), per channel of
    :data:`MAP_CHANNELS`, ready to rasterise around any ego pose."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        try:
            obj = json.loads(self.path.read_text())
        except json.JSONDecodeError as e:
            raise NuScenesError(f"{self.path}: not valid JSON (line {e.lineno}: {e.msg})") from e
        except (OSError, UnicodeDecodeError) as e:
            raise NuScenesError(f"{self.path}: cannot read map expansion ({e})") from e
        for key in ("node", "polygon", "line"):
            if not isinstance(obj.get(key), list):
                raise NuScenesError(f"{self.path}: map expansion lacks its {key!r} list")
        try:
            nodes = {n["token"]: (float(n["x"]), float(n["y"])) for n in obj["node"]}
            self._polygons = {p["token"]: p for p in obj["polygon"]}
            lines = {ln["token"]: ln["node_tokens"] for ln in obj["line"]}
            self._nodes = nodes
            self.layers: dict[str, _PolygonLayer | np.ndarray] = {}
            for ch in MAP_CHANNELS:
                if ch in _LINE_LAYERS:
                    self.layers[ch] = self._segments(
                        [lines[r["line_token"]] for r in obj.get(ch, [])]
                    )
                    continue
                if ch == "drivable_area":
                    tokens = [t for r in obj.get(ch, []) for t in r["polygon_tokens"]]
                elif ch == "intersection":
                    seg = obj.get("road_segment", [])
                    tokens = [r["polygon_token"] for r in seg if r.get("is_intersection")]
                else:
                    tokens = [r["polygon_token"] for r in obj.get(ch, [])]
                self.layers[ch] = self._polygon_layer(tokens)
        except (KeyError, TypeError, ValueError) as e:
            raise NuScenesError(
                f"{self.path}: malformed map expansion ({type(e).__name__}: {e})"
            ) from e

    def _xy(self, tokens: Sequence[str]) -> np.ndarray:
        return np.array([self._nodes[t] for t in tokens], np.float64).reshape(-1, 2)

    def _segments(self, node_lists: Iterable[Sequence[str]]) -> np.ndarray:
        segs = [np.concatenate([v[:-1], v[1:]], 1) for v in map(self._xy, node_lists) if len(v) > 1]
        return np.concatenate(segs, 0) if segs else np.zeros((0, 4))

    def _polygon_layer(self, tokens: Sequence[str]) -> _PolygonLayer:
        rings, ring_poly, ring_hole = [], [], []
        for k, tok in enumerate(tokens):
            poly = self._polygons[tok]
            for nodes, hole in [(poly["exterior_node_tokens"], False)] + [
                (h["node_tokens"], True) for h in poly.get("holes", [])
            ]:
                v = self._xy(nodes)
                if len(v) >= 3:
                    rings.append(v)
                    ring_poly.append(k)
                    ring_hole.append(hole)
        if not rings:
            return _PolygonLayer(np.zeros((0, 4)), np.zeros(0, np.int64), np.zeros((0, 4)))
        sizes = np.array([len(r) for r in rings])
        a = np.concatenate(rings, 0)
        ring = np.repeat(np.arange(len(rings)), sizes)
        first = np.repeat(np.cumsum(sizes) - sizes, sizes)
        nxt = np.arange(a.shape[0]) + 1
        nxt[np.cumsum(sizes) - 1] = first[np.cumsum(sizes) - 1]  # close each ring
        b = a[nxt]
        area2 = np.bincount(ring, a[:, 0] * b[:, 1] - b[:, 0] * a[:, 1], len(rings))
        want = np.where(np.array(ring_hole), -1.0, 1.0)
        flip = (np.sign(area2) * want < 0)[ring]
        a2, b2 = np.where(flip[:, None], b, a), np.where(flip[:, None], a, b)
        edge_poly = np.asarray(ring_poly)[ring]
        k = len(tokens)
        bbox = np.stack(
            [
                _reduce(np.minimum, a[:, 0], edge_poly, k, np.inf),
                _reduce(np.minimum, a[:, 1], edge_poly, k, np.inf),
                _reduce(np.maximum, a[:, 0], edge_poly, k, -np.inf),
                _reduce(np.maximum, a[:, 1], edge_poly, k, -np.inf),
            ],
            1,
        )
        return _PolygonLayer(np.concatenate([a2, b2], 1), edge_poly, bbox)

    def rasterize(self, ego: Rigid, grid: BEVGrid) -> np.ndarray:
        """``(M, H, W)`` uint8 map channels over ``grid`` in the ego frame of ``ego`` (ego ->
        global). Only polygons whose bounding box meets the grid's footprint are drawn."""
        corners = np.array(
            [
                [grid.x_min, grid.y_min],
                [grid.x_max, grid.y_min],
                [grid.x_min, grid.y_max],
                [grid.x_max, grid.y_max],
            ]
        )
        foot = ego.apply(np.concatenate([corners, np.zeros((4, 1))], 1))[:, :2]
        lo, hi = foot.min(0) - grid.resolution, foot.max(0) + grid.resolution
        out = np.zeros((len(MAP_CHANNELS), *grid.shape), np.uint8)
        for c, ch in enumerate(MAP_CHANNELS):
            layer = self.layers[ch]
            if isinstance(layer, np.ndarray):
                seg = layer
                keep = (np.minimum(seg[:, 0], seg[:, 2]) <= hi[0]) & (
                    np.maximum(seg[:, 0], seg[:, 2]) >= lo[0]
                )
                keep &= (np.minimum(seg[:, 1], seg[:, 3]) <= hi[1]) & (
                    np.maximum(seg[:, 1], seg[:, 3]) >= lo[1]
                )
                seg = seg[keep]
                ego_seg = np.concatenate(
                    [ego.xy_apply_inverse(seg[:, :2]), ego.xy_apply_inverse(seg[:, 2:])], 1
                )
                out[c] = rasterize_lines(ego_seg, grid)
                continue
            meet = (layer.bbox[:, 0] <= hi[0]) & (layer.bbox[:, 2] >= lo[0])
            meet &= (layer.bbox[:, 1] <= hi[1]) & (layer.bbox[:, 3] >= lo[1])
            e = layer.edges[meet[layer.edge_polygon]]
            ego_e = np.concatenate(
                [ego.xy_apply_inverse(e[:, :2]), ego.xy_apply_inverse(e[:, 2:])], 1
            )
            out[c] = rasterize_polygons(ego_e, grid)
        return out


def _reduce(fn: np.ufunc, values: np.ndarray, index: np.ndarray, n: int, fill: float) -> np.ndarray:
    out = np.full(n, fill)
    fn.at(out, index, values)
    return out
