"""Detection header (PIXOR parameterisation), target encoding, decoding and distance NMS.

Every pixel of the scene context ``C`` is an anchor at its cell centre. The header predicts a
confidence logit and ``(dx, dy, sin, cos)``: the centroid offset from the anchor in units of the
anchor spacing and the heading. An anchor is positive when its centre lies within ``pos_radius`` of a
detectable pedestrian's centroid (the nearest one wins), and the anchor whose cell holds the
centroid is always positive. Anchors near pedestrians that are not detectable (too few LiDAR points)
are ignored by the classification loss rather than called negatives.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from pedpnp.core.amp import upcast
from pedpnp.core.geometry import BEVGrid
from pedpnp.models.backbone import conv_gn_relu

OPERATING_POINTS = ("recall", "fixed")


@dataclass(frozen=True)
class DetectionConfig:
    """The config's ``detection`` block (its defaults are ``conf/config.yaml``'s, and a test keeps
    them equal). ``pos_radius`` (m) and ``min_points`` define the training targets and who counts
    as detectable; ``score_threshold``, ``pre_nms_top_k``, ``nms_radius``, ``max_detections`` and
    ``box_size`` the decoding (:func:`decode`); ``operating_point`` (``recall`` | ``fixed``) the cut
    before the head (see :class:`~pedpnp.models.pnp.PnPNet`); ``header_width`` the header's width.
    """

    pos_radius: float = 0.75
    min_points: int = 1
    score_threshold: float = 0.1
    operating_point: str = "recall"
    nms_radius: float = 0.3
    pre_nms_top_k: int = 256
    max_detections: int = 64
    box_size: tuple[float, float] = (0.6, 0.6)
    header_width: int = 64

    def __post_init__(self) -> None:
        if self.operating_point not in OPERATING_POINTS:
            raise ValueError(
                f"detection.operating_point = {self.operating_point!r}: allowed: "
                f"{', '.join(OPERATING_POINTS)}"
            )
        object.__setattr__(self, "box_size", tuple(float(v) for v in self.box_size))


class DetectionHeader(nn.Module):
    """Two separate 2-layer conv branches: ``scores (B, H, W)`` logits, ``offsets (B, 4, H, W)``."""

    def __init__(self, in_channels: int, width: int = 128) -> None:
        super().__init__()
        self.cls = nn.Sequential(conv_gn_relu(in_channels, width), nn.Conv2d(width, 1, 1))
        self.reg = nn.Sequential(conv_gn_relu(in_channels, width), nn.Conv2d(width, 4, 1))
        nn.init.constant_(self.cls[-1].bias, -4.6)  # prior 1 %: stable start for focal-free BCE

    def forward(self, context: Tensor) -> tuple[Tensor, Tensor]:
        return upcast(self.cls(context)[:, 0]), upcast(self.reg(context))


@dataclass
class DetectionTargets:
    """Per-anchor targets. ``labels (B, H, W)`` 1 positive / 0 negative / -1 ignored;
    ``offsets (B, 4, H, W)`` regression targets (valid where ``labels == 1``)."""

    labels: Tensor
    offsets: Tensor


def encode_targets(
    boxes: Tensor,
    batch_idx: Tensor,
    detectable: Tensor,
    grid: BEVGrid,
    num_frames: int,
    pos_radius: float,
    ignore_radius: float | None = None,
) -> DetectionTargets:
    """Anchor targets for ground-truth ``boxes (N, 5)`` on the anchor ``grid`` (the grid of ``C``).

    ``detectable (N,)`` marks pedestrians the detector is asked to find; the rest only create an
    ignore zone of ``ignore_radius`` (default ``pos_radius``).
    """
    h, w = grid.shape
    device = boxes.device
    labels = torch.zeros(num_frames, h, w, device=device)
    offsets = torch.zeros(num_frames, 4, h, w, device=device)
    if boxes.shape[0] == 0:
        return DetectionTargets(labels, offsets)
    ignore_radius = pos_radius if ignore_radius is None else ignore_radius
    centres = grid.cell_centres(device).reshape(-1, 2)  # (HW, 2)
    d = torch.cdist(boxes[:, :2].float(), centres)  # (N, HW)
    same = batch_idx[:, None] == torch.arange(num_frames, device=device)[None]  # (N, B)
    inf = torch.tensor(float("inf"), device=device)
    # (B, N, HW) distances, inf for actors of other frames; split by detectability.
    d_frame = torch.where(same.T[:, :, None], d[None], inf)
    det_d = torch.where(detectable[None, :, None], d_frame, inf)
    und_d = torch.where(~detectable[None, :, None], d_frame, inf)
    nearest_d, nearest = det_d.min(1)  # (B, HW)
    positive = nearest_d <= pos_radius
    # The anchor whose cell contains a detectable centroid is positive whatever the radius.
    rc = grid.pixel_index(boxes[:, :2])
    inside = grid.contains(boxes[:, :2]) & detectable
    flat = rc[:, 0] * w + rc[:, 1]
    positive[batch_idx[inside], flat[inside]] = True
    nearest[batch_idx[inside], flat[inside]] = torch.nonzero(inside)[:, 0]
    ignore = (und_d.min(1).values <= ignore_radius) & ~positive
    labels = torch.where(positive, 1.0, torch.where(ignore, -1.0, 0.0)).reshape(num_frames, h, w)
    target = boxes[nearest.reshape(-1)]  # (B*HW, 5)
    anchors = centres.repeat(num_frames, 1)
    enc = torch.stack(
        [
            (target[:, 0] - anchors[:, 0]) / grid.resolution,
            (target[:, 1] - anchors[:, 1]) / grid.resolution,
            torch.sin(target[:, 2]),
            torch.cos(target[:, 2]),
        ],
        -1,
    )
    offsets = enc.reshape(num_frames, h, w, 4).permute(0, 3, 1, 2).contiguous()
    return DetectionTargets(labels, offsets)


@dataclass
class Detections:
    """Decoded detections of a batch: ``boxes (D, 5)`` x, y, heading, length, width;
    ``scores (D,)`` probabilities; ``batch_idx (D,)``."""

    boxes: Tensor
    scores: Tensor
    batch_idx: Tensor


def decode(
    scores: Tensor,
    offsets: Tensor,
    grid: BEVGrid,
    box_size: tuple[float, float] = DetectionConfig.box_size,
    score_threshold: float = DetectionConfig.score_threshold,
    pre_nms_top_k: int = DetectionConfig.pre_nms_top_k,
    nms_radius: float = DetectionConfig.nms_radius,
    max_detections: int = DetectionConfig.max_detections,
) -> Detections:
    """Logits ``(B, H, W)`` and offsets ``(B, 4, H, W)`` -> NMS-ed :class:`Detections`.

    Per frame the ``pre_nms_top_k`` best anchors above ``score_threshold`` are decoded, reduced by
    :func:`distance_nms`, and the ``max_detections`` best kept. Batched over frames. The
    defaults are :class:`DetectionConfig`'s.
    """
    b, h, w = scores.shape
    prob = torch.sigmoid(scores).reshape(b, -1)
    k = min(pre_nms_top_k, h * w)
    top_p, top_i = prob.topk(k, dim=1)  # (B, k)
    centres = grid.cell_centres(scores.device).reshape(-1, 2)
    off = offsets.reshape(b, 4, -1).gather(2, top_i[:, None].expand(-1, 4, -1))  # (B, 4, k)
    xy = centres[top_i] + off[:, :2].transpose(1, 2) * grid.resolution  # (B, k, 2)
    heading = torch.atan2(off[:, 2], off[:, 3])  # (B, k)
    valid = top_p >= score_threshold
    keep = distance_nms(xy, top_p, valid, nms_radius)
    # Keep the best max_detections survivors per frame (scores are sorted descending).
    rank = torch.cumsum(keep.long(), 1)
    keep &= rank <= max_detections
    fi, ki = torch.nonzero(keep, as_tuple=True)
    n = fi.numel()
    size = torch.tensor(box_size, device=scores.device).expand(n, 2)
    boxes = torch.cat([xy[fi, ki], heading[fi, ki, None], size], 1)
    return Detections(boxes=boxes, scores=top_p[fi, ki], batch_idx=fi)


def distance_nms(xy: Tensor, scores: Tensor, valid: Tensor, radius: float) -> Tensor:
    """Greedy distance NMS, batched: ``xy (B, K, 2)``, ``scores (B, K)`` sorted descending.

    A candidate survives unless a surviving, higher-ranked candidate lies within ``radius``. The
    greedy result is the fixed point of ``keep_i = valid_i and not any_j<i(keep_j and close_ij)``;
    iterating it from ``keep = valid`` settles in at most K rounds and in practice in a few, each
    round one batched tensor operation instead of a Python loop over boxes.
    """
    k = xy.shape[1]
    close = torch.cdist(xy, xy) < radius
    higher = torch.ones(k, k, dtype=torch.bool, device=xy.device).tril(-1)  # j < i
    suppressors = close & higher[None]  # (B, i, j)
    keep = valid.clone()
    for _ in range(k):
        new = valid & ~(suppressors & keep[:, None, :]).any(-1)
        if torch.equal(new, keep):
            break
        keep = new
    return keep
