"""Edge frames through training and evaluation: no pedestrians, all invisible, on / outside the grid
border, a single pedestrian, detections without any truth. Every loss term must be finite (and give
finite gradients) and every metric a sane value (in range, or NaN where it is undefined)."""

from __future__ import annotations

import math

import pytest
import torch
from tests.helpers import factories
from torch import nn

from pedpnp.core.geometry import BEVGrid, rasterize_discs
from pedpnp.data.types import Batch
from pedpnp.training.curriculum import Curriculum
from pedpnp.training.module import PnPModule

INPUT = BEVGrid(-6.4, 6.4, -6.4, 6.4, 0.4)  # 32 x 32 -> scene 8 x 8 at 1.6 m
SCENE = INPUT.scaled(4)
T = 2


def make_module(gt_share: float) -> PnPModule:
    """The full SA-GNN (actor-actor, actor-scene and scene-actor messages) at width 4."""
    return factories.make_module(
        Curriculum(warmup_steps=0, drop=0.0, start=gt_share, floor=gt_share),
        width=4,
        header_layers=1,
        messages=True,
        head={"emb_channels": 4, "message_channels": 8, "actor_layers": 2, "coordconv": True},
    )


def batch(
    xy: list[tuple[float, float]], frames: int = 2, points: int = 10, future_step: float = 0.5
) -> Batch:
    """Pedestrians at ``xy`` (all in frame 0), walking +x; ``points`` LiDAR returns each."""
    n = len(xy)
    boxes = torch.zeros(n, 5)
    if n:
        boxes[:, :2] = torch.tensor(xy)
    boxes[:, 3:] = 0.6
    steps = torch.arange(1, T + 1).float()[None, :, None]
    future = boxes[:, None, :2] + steps * torch.tensor([future_step, 0.0])
    batch_idx = torch.zeros(n, dtype=torch.long)
    lidar = torch.zeros(frames, 3, *INPUT.shape)
    inside = INPUT.contains(boxes[:, :2].numpy()) if n else []
    if points and n:
        rc = INPUT.pixel_index(boxes[inside][:, :2])
        lidar[0, 0, rc[:, 0], rc[:, 1]] = 1.0
    occ = torch.zeros(frames, T, *SCENE.shape)
    occ[0] = torch.from_numpy(
        rasterize_discs(future.numpy(), torch.ones(n, T).bool().numpy(), SCENE, 0.3)
    )
    return Batch(
        lidar=lidar,
        map=torch.zeros(frames, 2, *INPUT.shape),
        gt_boxes=boxes,
        gt_future=future,
        gt_future_valid=torch.ones(n, T, dtype=torch.bool),
        gt_num_points=torch.full((n,), points),
        batch_idx=batch_idx,
        occupancy=occ,
        meta=[{} for _ in range(frames)],
    )


class PlantedDetector(nn.Module):
    """A detector that reports confident pedestrians at fixed scene cells (and nothing else)."""

    def __init__(self, cells: list[tuple[int, int]], frames: int = 2) -> None:
        super().__init__()
        self.cells, self.frames = cells, frames
        self.bias = nn.Parameter(torch.zeros(()))  # something for the optimiser

    def forward(self, context: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        b, _, h, w = context.shape
        scores = torch.full((b, h, w), -10.0) + self.bias
        for r, c in self.cells:
            scores[0, r, c] = 10.0
        offsets = torch.zeros(b, 4, h, w)
        offsets[:, 3] = 1.0  # cos = 1: heading 0
        return scores, offsets + self.bias


CASES = {
    "no pedestrians": (batch([]), None),
    "all invisible (no LiDAR points)": (batch([(1.0, 1.0), (-2.0, 3.0)], points=0), None),
    "on and outside the grid border": (
        batch([(6.39, 0.0), (-6.4, -6.4), (0.0, 6.35)], future_step=2.0),  # futures leave it
        None,
    ),
    "a single pedestrian": (batch([(0.3, -0.2)]), None),
    "detections without any truth": (batch([]), [(1, 1), (6, 2)]),
    "detections far from the truth": (batch([(-5.0, -5.0)]), [(6, 6)]),
}


def sane(values: dict[str, float]) -> None:
    for key, v in values.items():
        assert math.isnan(v) or math.isfinite(v), (key, v)
        if math.isnan(v):
            continue
        if "_ap" in key or key.endswith("_map") or "recall" in key or "precision" in key:
            assert -1e-6 <= v <= 1 + 1e-6, (key, v)
        if key.startswith(("scene_ace", "scene_mce")):
            assert 0 <= v <= 100, (key, v)
        if "count" in key or "outside" in key or "rmse" in key or key == "scene_base_rate":
            assert v >= 0, (key, v)
        if key.startswith("undetected_occupancy"):
            assert 0 <= v <= 1, (key, v)


@pytest.mark.parametrize("case", list(CASES))
@pytest.mark.parametrize("gt_share", [1.0, 0.0])  # head on ground truth / on detections
def test_edge_frame_trains_and_evaluates(case, gt_share):
    torch.manual_seed(0)
    data, cells = CASES[case]
    module = make_module(gt_share)
    if cells is not None:
        module.net.detector = PlantedDetector(cells)
    loss = module.training_step(data, 0)
    assert loss is not None and torch.isfinite(loss), case
    loss.backward()
    for name, p in module.named_parameters():
        assert p.grad is None or torch.isfinite(p.grad).all(), name
    module.eval()
    for stage in ("val", "test"):
        with torch.no_grad():
            module._eval_step(data, stage)
        values, _ = module.summary(stage)
        sane(values)
        n_truth = int((data.gt_num_points >= 1).sum())
        assert values["motion_count_all_tp"] <= n_truth
        assert values["scene_base_rate"] == pytest.approx(float(data.occupancy.float().mean()))
        if cells is not None and n_truth == 0:  # detections, nothing to find: AP is undefined
            assert math.isnan(values["det_ap_0.5"])
            assert values["motion_count_all_tp"] == 0
        for m in module.metrics[stage].values():
            m.reset()


def test_empty_frames_give_defined_detection_and_occupancy_metrics():
    """Extends tests/lit/test_module.py's empty-frame check to the whole metric summary."""
    module = make_module(1.0).eval()
    data = batch([])
    with torch.no_grad():
        module._eval_step(data, "val")
    values, _ = module.summary("val")
    sane(values)
    assert values["scene_base_rate"] == 0.0
    assert values["undetected_count"] == 0.0
