"""BEV grids, SE(2) poses and every warp of the platform, defined once.

Convention (the only place it is written down):

* Ego frame at t0: x forward, y left, metres.
* A :class:`BEVGrid` covers ``[x_min, x_max) x [y_min, y_max)`` with square cells of ``resolution``
  metres. A tensor over the grid has shape ``(..., H, W)`` with ``H = (y_max - y_min) / res`` rows and
  ``W = (x_max - x_min) / res`` columns. **Row index grows with y, column index grows with x**:
  ``col = floor((x - x_min) / res)``, ``row = floor((y - y_min) / res)``. Plot with
  ``imshow(..., origin="lower")`` and x to the right, y up.
* ``grid_sample`` normalised coordinates (``align_corners=False``) are then an affine, flip-free map of
  metric coordinates: ``u = 2 (x - x_min) / (x_max - x_min) - 1`` (columns), ``v`` likewise for y (rows).
* A pose is ``(x, y, heading)``; an actor frame has its origin at the box centroid and x along heading.
  The actor grid is a :class:`BEVGrid` expressed in the actor frame.

Every warp is one ``affine_grid`` + ``grid_sample`` over all actors at once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor


@dataclass(frozen=True)
class BEVGrid:
    """An axis-aligned metric grid; see the module docstring for the row/column convention."""

    x_min: float
    x_max: float
    y_min: float
    y_max: float
    resolution: float

    def __post_init__(self) -> None:
        for name, lo, hi in (("x", self.x_min, self.x_max), ("y", self.y_min, self.y_max)):
            if not hi > lo:
                raise ValueError(f"BEVGrid: {name}_max ({hi}) must exceed {name}_min ({lo})")
            cells = (hi - lo) / self.resolution
            if abs(cells - round(cells)) > 1e-6:
                raise ValueError(
                    f"BEVGrid: {name} extent {hi - lo} m is not a whole number of "
                    f"{self.resolution} m cells"
                )

    @property
    def height(self) -> int:
        """Number of rows (cells along y)."""
        return round((self.y_max - self.y_min) / self.resolution)

    @property
    def width(self) -> int:
        """Number of columns (cells along x)."""
        return round((self.x_max - self.x_min) / self.resolution)

    @property
    def shape(self) -> tuple[int, int]:
        return (self.height, self.width)

    def scaled(self, factor: int) -> BEVGrid:
        """The same extent with cells ``factor`` times larger (a down-sampled feature map)."""
        return BEVGrid(self.x_min, self.x_max, self.y_min, self.y_max, self.resolution * factor)

    @staticmethod
    def centred(height: int, width: int, resolution: float, offset_x: float = 0.0) -> BEVGrid:
        """A ``height x width`` grid centred on the origin, shifted by ``offset_x`` along x."""
        hx, hy = width * resolution / 2, height * resolution / 2
        return BEVGrid(-hx + offset_x, hx + offset_x, -hy, hy, resolution)

    def world_to_pixel(self, xy: np.ndarray | Tensor) -> np.ndarray | Tensor:
        """Continuous ``(row, col)`` of metric points ``(..., 2)``; cell ``[r, c]`` spans ``[r, r+1)``."""
        col = (xy[..., 0] - self.x_min) / self.resolution
        row = (xy[..., 1] - self.y_min) / self.resolution
        stack = torch.stack if isinstance(xy, Tensor) else np.stack
        return stack([row, col], -1)

    def pixel_index(self, xy: np.ndarray | Tensor) -> np.ndarray | Tensor:
        """Integer ``(row, col)`` of the cell containing each point (may lie outside the grid)."""
        rc = self.world_to_pixel(xy)
        return rc.floor().long() if isinstance(rc, Tensor) else np.floor(rc).astype(np.int64)

    def pixel_to_world(self, rc: np.ndarray | Tensor) -> np.ndarray | Tensor:
        """Metric ``(x, y)`` of continuous pixel coordinates ``(..., 2)`` given as ``(row, col)``."""
        x = rc[..., 1] * self.resolution + self.x_min
        y = rc[..., 0] * self.resolution + self.y_min
        stack = torch.stack if isinstance(rc, Tensor) else np.stack
        return stack([x, y], -1)

    def cell_centres(self, device: torch.device | None = None) -> Tensor:
        """``(H, W, 2)`` metric ``(x, y)`` of every cell centre."""
        rows = torch.arange(self.height, device=device, dtype=torch.float32) + 0.5
        cols = torch.arange(self.width, device=device, dtype=torch.float32) + 0.5
        rr, cc = torch.meshgrid(rows, cols, indexing="ij")
        return self.pixel_to_world(torch.stack([rr, cc], -1))

    def contains(self, xy: np.ndarray | Tensor) -> np.ndarray | Tensor:
        """Boolean mask of points inside the grid's extent."""
        x, y = xy[..., 0], xy[..., 1]
        return (x >= self.x_min) & (x < self.x_max) & (y >= self.y_min) & (y < self.y_max)

    def normalised_from_metric(self) -> Tensor:
        """``(3, 3)`` affine taking metric ``(x, y, 1)`` to ``grid_sample`` coordinates ``(u, v, 1)``."""
        sx = 2.0 / (self.x_max - self.x_min)
        sy = 2.0 / (self.y_max - self.y_min)
        return torch.tensor(
            [[sx, 0.0, -1.0 - self.x_min * sx], [0.0, sy, -1.0 - self.y_min * sy], [0.0, 0.0, 1.0]]
        )

    def metric_from_normalised(self) -> Tensor:
        """Inverse of :meth:`normalised_from_metric`."""
        return torch.linalg.inv(self.normalised_from_metric())


def se2_matrix(poses: Tensor) -> Tensor:
    """``(N, 3)`` poses ``(x, y, heading)`` to ``(N, 3, 3)`` homogeneous local-to-parent transforms."""
    c, s = torch.cos(poses[:, 2]), torch.sin(poses[:, 2])
    zeros, ones = torch.zeros_like(c), torch.ones_like(c)
    return torch.stack(
        [
            torch.stack([c, -s, poses[:, 0]], -1),
            torch.stack([s, c, poses[:, 1]], -1),
            torch.stack([zeros, zeros, ones], -1),
        ],
        -2,
    )


def se2_inverse(mats: Tensor) -> Tensor:
    """Inverse of rigid ``(N, 3, 3)`` transforms without a general matrix inverse."""
    rot_t = mats[:, :2, :2].transpose(1, 2)
    trans = -rot_t @ mats[:, :2, 2:]
    bottom = mats[:, 2:, :]
    return torch.cat([torch.cat([rot_t, trans], 2), bottom], 1)


def transform_points(mats: Tensor, xy: Tensor) -> Tensor:
    """Apply ``(N, 3, 3)`` transforms to points ``(N, ..., 2)`` (one transform per leading index)."""
    shape = xy.shape
    flat = xy.reshape(shape[0], math.prod(shape[1:-1]), 2)
    out = flat @ mats[:, :2, :2].transpose(1, 2) + mats[:, None, :2, 2]
    return out.reshape(shape)


def world_to_actor(poses: Tensor, xy: Tensor) -> Tensor:
    """Ego-frame points ``(N, ..., 2)`` into each actor's frame, given actor poses ``(N, 3)``."""
    return transform_points(se2_inverse(se2_matrix(poses)), xy)


def _sample_grid(dst_norm_to_src_norm: Tensor, out_hw: tuple[int, int]) -> Tensor:
    """``(N, 3, 3)`` output-normalised -> input-normalised affines to an ``(N, h, w, 2)`` grid."""
    n = dst_norm_to_src_norm.shape[0]
    return F.affine_grid(
        dst_norm_to_src_norm[:, :2, :], [n, 1, out_hw[0], out_hw[1]], align_corners=False
    )


def warp_affines(src_grid: BEVGrid, dst_grid: BEVGrid, dst_to_src: Tensor) -> Tensor:
    """Normalised affines ``(N, 3, 3)`` for sampling ``src`` at the cells of ``dst``.

    ``dst_to_src`` ``(N, 3, 3)`` maps metric points of the destination frame into the source frame.
    """
    src_n = src_grid.normalised_from_metric().to(dst_to_src)
    dst_m = dst_grid.metric_from_normalised().to(dst_to_src)
    return src_n @ dst_to_src @ dst_m


def frame_slots(batch_idx: Tensor, num_frames: int) -> tuple[Tensor, int]:
    """Position of each actor within its frame and the largest actor count of any frame."""
    if batch_idx.numel() == 0:
        return batch_idx.clone(), 0
    order = torch.argsort(batch_idx, stable=True)
    counts = torch.bincount(batch_idx, minlength=num_frames)
    starts = torch.cumsum(counts, 0) - counts
    slot_sorted = (
        torch.arange(batch_idx.numel(), device=batch_idx.device) - starts[batch_idx[order]]
    )
    slots = torch.empty_like(slot_sorted)
    slots[order] = slot_sorted
    return slots, int(counts.max())


def rotated_roi_align(
    features: Tensor,
    scene_grid: BEVGrid,
    poses: Tensor,
    batch_idx: Tensor,
    actor_grid: BEVGrid,
) -> Tensor:
    """Rotated RoIAlign: bilinear samples of ``features`` on each actor's grid.

    Args:
        features: ``(B, C, H, W)`` on ``scene_grid``.
        poses: ``(N, 3)`` actor poses ``(x, y, heading)`` in the scene (ego) frame.
        batch_idx: ``(N,)`` frame of each actor.
        actor_grid: the RoI, in the actor frame.

    Returns:
        ``(N, C, h_I, w_I)``. One ``grid_sample`` for all actors; features are not copied per actor:
        the per-frame grids are padded to the largest actor count and sampled frame by frame in one call.
    """
    b, c = features.shape[:2]
    h, w = actor_grid.shape
    n = poses.shape[0]
    if n == 0:
        return features.new_zeros(0, c, h, w)
    theta = warp_affines(scene_grid, actor_grid, se2_matrix(poses.float()).to(features))
    grid = _sample_grid(theta, (h, w))  # (N, h, w, 2)
    slots, n_max = frame_slots(batch_idx, b)
    padded = grid.new_full((b, n_max, h, w, 2), 2.0)  # out-of-range: sampled as zeros
    padded[batch_idx, slots] = grid
    out = F.grid_sample(
        features, padded.reshape(b, n_max * h, w, 2), mode="bilinear", align_corners=False
    )
    out = out.reshape(b, c, n_max, h, w).permute(0, 2, 1, 3, 4)
    return out[batch_idx, slots]


def actor_to_scene(
    actor_maps: Tensor,
    actor_grid: BEVGrid,
    poses: Tensor,
    scene_grid: BEVGrid,
) -> Tensor:
    """Warp per-actor maps ``(N, C, h_I, w_I)`` into the scene grid: ``(N, C, H_s, W_s)``.

    Scene cells outside an actor's grid get 0. Bilinear; one ``grid_sample`` for all actors.
    """
    n = actor_maps.shape[0]
    if n == 0:
        return actor_maps.new_zeros(0, actor_maps.shape[1], *scene_grid.shape)
    scene_to_actor = se2_inverse(se2_matrix(poses.float()).to(actor_maps))
    theta = warp_affines(actor_grid, scene_grid, scene_to_actor)
    grid = _sample_grid(theta, scene_grid.shape)
    return F.grid_sample(actor_maps, grid, mode="bilinear", align_corners=False)


def actor_to_actor(
    maps: Tensor, src_poses: Tensor, dst_poses: Tensor, actor_grid: BEVGrid
) -> Tensor:
    """``T_{j->i}``: each sender's map ``(E, C, h_I, w_I)`` resampled onto its receiver's actor grid.

    ``src_poses``, ``dst_poses`` ``(E, 3)``: sender and receiver poses in the ego frame. A feature at
    a world point of the sender's map lands at the same world point in the receiver's map; cells of
    the receiver's grid outside the sender's grid get 0. One ``grid_sample`` for all edges.
    """
    e = maps.shape[0]
    if e == 0:
        return maps.new_zeros(0, maps.shape[1], *actor_grid.shape)
    src_m = se2_matrix(src_poses.float()).to(maps)
    dst_m = se2_matrix(dst_poses.float()).to(maps)
    theta = warp_affines(actor_grid, actor_grid, se2_inverse(src_m) @ dst_m)
    grid = _sample_grid(theta, actor_grid.shape)
    return F.grid_sample(maps, grid, mode="bilinear", align_corners=False)


def aggregate_occupancy(
    pmf: Tensor,
    actor_grid: BEVGrid,
    poses: Tensor,
    batch_idx: Tensor,
    scene_grid: BEVGrid,
    num_frames: int,
    eps: float = 1e-6,
) -> Tensor:
    """Scene occupancy ``P_agg = 1 - prod_n (1 - p'_n)`` from actor pmfs (paper appendix).

    ``pmf`` ``(N, T, h_I, w_I)`` is resampled into the scene grid as a density (bilinear), times the
    scene cell area, then re-normalised per actor and step so that each actor's scene mass equals
    its pmf mass whose cell centres fall inside the scene. Returns ``(B, T, H_s, W_s)``.
    """
    t = pmf.shape[1]
    # accumulate the log-survival in at least fp32 (under bf16 autocast pmf may be bf16)
    acc = torch.promote_types(pmf.dtype, torch.float32)
    out_log = pmf.new_zeros(num_frames, t, *scene_grid.shape, dtype=acc)
    if pmf.shape[0] == 0:
        return out_log
    density = pmf / actor_grid.resolution**2
    p = actor_to_scene(density, actor_grid, poses, scene_grid) * scene_grid.resolution**2
    centres = actor_grid.cell_centres(pmf.device).reshape(1, -1, 2).expand(pmf.shape[0], -1, -1)
    inside = scene_grid.contains(transform_points(se2_matrix(poses.float()).to(pmf), centres))
    mass_inside = (pmf.flatten(2) * inside[:, None, :]).sum(-1)  # (N, T)
    resampled = p.flatten(2).sum(-1)
    scale = torch.where(resampled > eps, mass_inside / resampled.clamp_min(eps), 0.0)
    p = (p * scale[..., None, None]).clamp(0.0, 1.0 - eps)
    out_log.index_add_(0, batch_idx, torch.log1p(-p).to(acc))
    return 1.0 - torch.exp(out_log)


def rasterize_discs(
    centres: np.ndarray, valid: np.ndarray, grid: BEVGrid, radius: float
) -> np.ndarray:
    """Occupancy ``(T, H, W)`` uint8 of discs of ``radius`` at ``centres`` ``(N, T, 2)``.

    A cell is occupied at step t when its centre lies within ``radius`` of a valid centroid, and the
    cell containing each valid, in-grid centroid is always occupied, so every pedestrian marks at
    least one cell however coarse the grid.
    """
    n, t = centres.shape[:2]
    out = np.zeros((t, grid.height, grid.width), np.uint8)
    if n == 0:
        return out
    reach = math.ceil(radius / grid.resolution) + 1
    offs = np.arange(-reach, reach + 1)
    dr, dc = np.meshgrid(offs, offs, indexing="ij")
    rc = grid.pixel_index(centres)  # (N, T, 2)
    rows = rc[..., 0, None, None] + dr
    cols = rc[..., 1, None, None] + dc
    cx = grid.x_min + (cols + 0.5) * grid.resolution
    cy = grid.y_min + (rows + 0.5) * grid.resolution
    d2 = (cx - centres[..., 0, None, None]) ** 2 + (cy - centres[..., 1, None, None]) ** 2
    hit = (d2 <= radius**2) | ((dr == 0) & (dc == 0))
    hit &= valid[..., None, None] & (rows >= 0) & (rows < grid.height)
    hit &= (cols >= 0) & (cols < grid.width)
    steps = np.broadcast_to(np.arange(t)[None, :, None, None], hit.shape)
    out[steps[hit], rows[hit], cols[hit]] = 1
    return out


def rasterize_discs_batched(
    centres: Tensor,
    valid: Tensor,
    batch_idx: Tensor,
    num_frames: int,
    grid: BEVGrid,
    radius: float,
) -> Tensor:
    """:func:`rasterize_discs` in torch for every actor of a batch at once: bool occupancy
    ``(B, T, H, W)`` of the discs of ``radius`` at ``centres (N, T, 2)`` (``valid (N, T)``), each
    actor drawn into its frame ``batch_idx (N,)`` in ``[0, B)``, ``B = num_frames``.

    The same rule and the same arithmetic as the numpy version, so it gives the same cells (the
    metrics rebuild parts of the occupancy target with it): the centroid's cell in the centres'
    own dtype (:meth:`BEVGrid.pixel_index`), cell centres and squared distances in float64. A cell
    is occupied when its centre lies within ``radius`` of a valid centroid, and the cell holding a
    valid, in-grid centroid always is. Entries where ``valid`` is False are never read (NaN is
    fine). One scatter over the ``N * T * (2 r + 1)^2`` candidate cells, ``r = ceil(radius / res) +
    1``; no loop over actors.
    """
    T = int(centres.shape[1]) if centres.ndim == 3 else 0
    H, W = grid.shape
    dev = centres.device
    out = torch.zeros(num_frames * T * H * W, dtype=torch.bool, device=dev)
    if centres.shape[0] == 0 or T == 0:
        return out.view(num_frames, T, H, W)
    valid = valid.to(dev).bool()
    xy = torch.where(valid[..., None], centres.detach(), torch.zeros_like(centres))
    reach = math.ceil(radius / grid.resolution) + 1
    offs = torch.arange(-reach, reach + 1, device=dev)
    dr, dc = torch.meshgrid(offs, offs, indexing="ij")
    rc = grid.pixel_index(xy)  # (N, T, 2), in the centres' dtype as numpy does
    rows = rc[..., 0, None, None] + dr  # (N, T, K, K)
    cols = rc[..., 1, None, None] + dc
    cx = grid.x_min + (cols.double() + 0.5) * grid.resolution
    cy = grid.y_min + (rows.double() + 0.5) * grid.resolution
    x, y = xy[..., 0, None, None].double(), xy[..., 1, None, None].double()
    d2 = (cx - x) ** 2 + (cy - y) ** 2
    hit = (d2 <= radius**2) | ((dr == 0) & (dc == 0))
    hit &= valid[..., None, None] & (rows >= 0) & (rows < H) & (cols >= 0) & (cols < W)
    frame = batch_idx.to(dev).long()[:, None, None, None]
    step = torch.arange(T, device=dev)[None, :, None, None]
    flat = ((frame * T + step) * H + rows) * W + cols
    out[flat[hit]] = True
    return out.view(num_frames, T, H, W)


def wrap_angle(a: np.ndarray | Tensor) -> np.ndarray | Tensor:
    """Angles wrapped to ``[-pi, pi)``."""
    return (a + math.pi) % (2 * math.pi) - math.pi


# --------------------------------------------------------------------------------------------
# NumPy: SE(2) poses, box footprints and rigid 3-D transforms (data preparation, plots)


def ego_to_world(xy: np.ndarray, ego_pose: np.ndarray) -> np.ndarray:
    """Points ``(..., 2)`` in the frame of the pose ``(x, y, heading)`` to world coordinates."""
    c, s = np.cos(ego_pose[2]), np.sin(ego_pose[2])
    x = xy[..., 0] * c - xy[..., 1] * s + ego_pose[0]
    y = xy[..., 0] * s + xy[..., 1] * c + ego_pose[1]
    return np.stack([x, y], -1)


def world_to_ego(xy: np.ndarray, ego_pose: np.ndarray) -> np.ndarray:
    """World points ``(..., 2)`` into the frame of the pose ``(x, y, heading)``."""
    c, s = np.cos(ego_pose[2]), np.sin(ego_pose[2])
    dx, dy = xy[..., 0] - ego_pose[0], xy[..., 1] - ego_pose[1]
    return np.stack([dx * c + dy * s, -dx * s + dy * c], -1)


def boxes_to_ego(boxes: np.ndarray, ego_pose: np.ndarray) -> np.ndarray:
    """World boxes ``(B, >=3)`` cx, cy, heading, ... into the ego frame (centre and heading move,
    the other columns are kept)."""
    out = boxes.copy()
    out[:, :2] = world_to_ego(boxes[:, :2], ego_pose)
    out[:, 2] = (boxes[:, 2] - ego_pose[2] + np.pi) % (2 * np.pi) - np.pi
    return out


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """Footprint corners ``(N, 4, 2)`` of boxes ``(N, >=5)`` cx, cy, heading, length, width (front
    left, front right, rear right, rear left)."""
    x, y, h, length, width = (boxes[:, i] for i in range(5))
    c, s = np.cos(h), np.sin(h)
    dx = np.array([1, 1, -1, -1])[None] * length[:, None] / 2
    dy = np.array([1, -1, -1, 1])[None] * width[:, None] / 2
    return np.stack(
        [
            x[:, None] + c[:, None] * dx - s[:, None] * dy,
            y[:, None] + s[:, None] * dx + c[:, None] * dy,
        ],
        -1,
    )


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` of quaternions ``(..., 4)`` ``[w, x, y, z]`` (normalised
    first). ``R @ v`` rotates a vector from the local frame into the parent frame."""
    q = np.asarray(q, np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


@dataclass(frozen=True)
class Rigid:
    """A rigid 3-D transform local -> parent: ``p_parent = R @ p_local + t`` (``R (3, 3)``,
    ``t (3,)``)."""

    R: np.ndarray
    t: np.ndarray

    @staticmethod
    def from_quaternion(rotation: np.ndarray, translation: np.ndarray) -> Rigid:
        """From a ``[w, x, y, z]`` quaternion and a translation (metres)."""
        return Rigid(quaternion_to_matrix(rotation), np.asarray(translation, float))

    def inverse(self) -> Rigid:
        """Parent -> local."""
        return Rigid(self.R.T, -self.R.T @ self.t)

    def __matmul__(self, other: Rigid) -> Rigid:
        """``self @ other``: apply ``other`` first."""
        return Rigid(self.R @ other.R, self.R @ other.t + self.t)

    def apply(self, p: np.ndarray) -> np.ndarray:
        """Points ``(..., 3)`` local -> parent."""
        return p @ self.R.T + self.t

    def apply_inverse(self, p: np.ndarray) -> np.ndarray:
        """Points ``(..., 3)`` parent -> local (``(p - t) @ R``, no inverse built)."""
        return (p - self.t) @ self.R

    def xy_apply_inverse(self, xy: np.ndarray) -> np.ndarray:
        """Parent points ``(..., 2)``, taken at the transform's height, into the local ``(x, y)``."""
        z = np.full((*xy.shape[:-1], 1), self.t[2])
        return self.apply_inverse(np.concatenate([xy, z], -1))[..., :2]
