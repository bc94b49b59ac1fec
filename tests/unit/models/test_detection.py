"""Detection targets, decoding and distance NMS."""

import math

import torch

from pedpnp.core.geometry import BEVGrid
from pedpnp.models.detection import decode, distance_nms, encode_targets

GRID = BEVGrid(-8.0, 8.0, -8.0, 8.0, 1.0)


def _logits_from(labels: torch.Tensor) -> torch.Tensor:
    return torch.where(labels == 1, 8.0, -8.0)


def test_encode_decode_round_trip():
    boxes = torch.tensor(
        [[1.3, -2.7, 0.5, 0.6, 0.6], [-4.2, 3.9, -2.0, 0.6, 0.6], [2.6, 5.1, 3.0, 0.6, 0.6]]
    )
    batch_idx = torch.tensor([0, 0, 1])
    t = encode_targets(boxes, batch_idx, torch.ones(3, dtype=torch.bool), GRID, 2, 0.75)
    # only the cells of each centroid are within 0.75 m here; each is positive
    assert t.labels.eq(1).sum((1, 2)).tolist()[0] >= 2
    det = decode(_logits_from(t.labels), t.offsets, GRID, score_threshold=0.5, nms_radius=0.3)
    for frame in (0, 1):
        got = det.boxes[det.batch_idx == frame]
        want = boxes[batch_idx == frame]
        # every decoded box is one of the frame's truths, exactly (NMS merges the duplicates)
        d = torch.cdist(got[:, :2], want[:, :2])
        assert d.min(1).values.max() < 1e-4
        assert len(got) == len(want)
        j = d.argmin(1)
        dh = torch.atan2(torch.sin(got[:, 2] - want[j, 2]), torch.cos(got[:, 2] - want[j, 2]))
        assert dh.abs().max() < 1e-4


def test_undetectable_pedestrians_are_ignored_not_negative():
    boxes = torch.tensor([[0.5, 0.5, 0.0, 0.6, 0.6], [-5.5, -5.5, 0.0, 0.6, 0.6]])
    detectable = torch.tensor([True, False])
    t = encode_targets(boxes, torch.tensor([0, 0]), detectable, GRID, 1, 0.75)
    r, c = GRID.pixel_index(boxes[:, :2]).tolist()[1]
    assert t.labels[0, r, c] == -1
    r0, c0 = GRID.pixel_index(boxes[:, :2]).tolist()[0]
    assert t.labels[0, r0, c0] == 1
    assert (t.labels == 0).sum() > 200


def _greedy_nms(xy, scores, radius):
    keep = []
    for i in range(len(scores)):
        if all(math.dist(xy[i], xy[j]) >= radius for j in keep):
            keep.append(i)
    return keep


def test_distance_nms_equals_brute_force_greedy():
    g = torch.Generator().manual_seed(0)
    for _ in range(20):
        xy = torch.rand(2, 40, 2, generator=g) * 3
        scores = torch.rand(2, 40, generator=g).sort(1, descending=True).values
        keep = distance_nms(xy, scores, torch.ones(2, 40, dtype=torch.bool), radius=0.5)
        for b in range(2):
            want = _greedy_nms(xy[b].tolist(), scores[b].tolist(), 0.5)
            assert torch.nonzero(keep[b])[:, 0].tolist() == want


def test_decode_respects_threshold_and_max_detections():
    logits = torch.full((1, 16, 16), -10.0)
    logits[0, 2, 3] = 3.0
    logits[0, 10, 12] = 2.0
    logits[0, 5, 5] = -1.0  # p = 0.27
    det = decode(logits, torch.zeros(1, 4, 16, 16), GRID, score_threshold=0.3)
    assert det.scores.shape == (2,)
    assert torch.allclose(det.boxes[0, :2], GRID.cell_centres()[2, 3])
    det1 = decode(logits, torch.zeros(1, 4, 16, 16), GRID, score_threshold=0.1, max_detections=1)
    assert det1.scores.shape == (1,)
