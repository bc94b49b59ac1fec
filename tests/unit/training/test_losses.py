"""Loss terms: hard-negative mining ratio, ignore labels, reductions."""

import pytest
import torch
import torch.nn.functional as F

from pedpnp.core.geometry import BEVGrid, world_to_actor
from pedpnp.models.motion.categorical import CategoricalMotion
from pedpnp.training.losses import (
    LossWeights,
    detection_class_loss,
    detection_reg_loss,
    grid_border_future,
    hard_negative_mask,
    motion_nll_loss,
    scene_occupancy_loss,
)


def test_hard_negative_mining_keeps_three_negatives_per_positive_hardest_first():
    labels = torch.zeros(2, 100)
    labels[0, :5] = 1
    labels[0, 5:10] = -1  # ignored: never selected
    loss = torch.rand(2, 100)
    loss[0, 5:10] = 100.0
    mask = hard_negative_mask(loss, labels, ratio=3.0, min_negatives=4)
    assert mask[0].sum() == 5 + 15
    assert mask[0, :5].all() and not mask[0, 5:10].any()
    chosen = loss[0][mask[0] & (labels[0] == 0)]
    rest = loss[0][~mask[0] & (labels[0] == 0)]
    assert chosen.min() >= rest.max()
    assert mask[1].sum() == 4  # no positives: min_negatives hardest negatives


def test_class_loss_ignores_ignored_anchors():
    labels = torch.zeros(1, 4, 4)
    labels[0, 0, 0] = 1
    labels[0, 3, 3] = -1
    logits = torch.zeros(1, 4, 4, requires_grad=True)
    loss = detection_class_loss(logits, labels, ratio=3.0, min_negatives=1)
    loss.backward()
    assert logits.grad[0, 3, 3] == 0
    assert logits.grad[0, 0, 0] < 0


def test_scene_loss_is_small_for_the_truth_and_large_for_its_opposite():
    target = (torch.rand(2, 3, 8, 8) > 0.9).float()
    good = scene_occupancy_loss(target * 0.98 + 0.01, target)
    bad = scene_occupancy_loss(1 - target * 0.98 - 0.01, target)
    assert good < 0.05 < 2.0 < bad


def test_loss_weights_refuse_negative():
    try:
        LossWeights(scene=-1.0)
    except ValueError as e:
        assert "scene" in str(e)
    else:
        raise AssertionError("negative weight accepted")


def test_sum_reduction_is_the_mean_times_samples_per_frame():
    """``sum`` = the paper's sums per frame: mean x (selected samples) / frames, for every term."""
    g = torch.Generator().manual_seed(0)
    b, t = 3, 2
    logits = torch.randn(b, 8, 8, generator=g)
    labels = (torch.rand(b, 8, 8, generator=g) < 0.1).float()
    mask = hard_negative_mask(
        F.binary_cross_entropy_with_logits(logits, labels, reduction="none").reshape(b, -1),
        labels.reshape(b, -1),
    )
    mean = detection_class_loss(logits, labels)
    total = detection_class_loss(logits, labels, reduction="sum")
    assert total == pytest.approx(float(mean) * int(mask.sum()) / b, rel=1e-5)
    nll, w = torch.rand(5, t, generator=g), torch.rand(5, t, generator=g) < 0.6
    assert motion_nll_loss(nll, w, b, "sum") == pytest.approx(float(nll[w].sum()) / b, rel=1e-6)
    assert motion_nll_loss(nll, w, b, "mean") == pytest.approx(float(nll[w].mean()), rel=1e-6)
    offsets, targets = torch.randn(b, 4, 8, 8, generator=g), torch.randn(b, 4, 8, 8, generator=g)
    reg_mean = detection_reg_loss(offsets, targets, labels)
    reg_sum = detection_reg_loss(offsets, targets, labels, reduction="sum")
    assert reg_sum == pytest.approx(float(reg_mean) * int(labels.sum()) / b, rel=1e-5)
    probs = torch.rand(b, t, 8, 8, generator=g)
    occ = (torch.rand(b, t, 8, 8, generator=g) < 0.05).float()
    ratio = scene_occupancy_loss(probs, occ, reduction="sum") / scene_occupancy_loss(probs, occ)
    assert ratio > 1.0  # sums grow with the samples; the mean does not
    with pytest.raises(ValueError, match=r"loss\.reduction.*allowed: sum, mean"):
        detection_class_loss(logits, labels, reduction="avg")


def test_off_grid_targets_train_the_border_cell_in_their_direction():
    grid = BEVGrid.centred(4, 4, 1.0)  # x, y in [-2, 2)
    poses = torch.tensor([[10.0, -3.0, 0.5 * torch.pi]])  # actor x axis = ego y axis
    local = torch.tensor([[[0.3, 0.4], [8.0, 0.0], [-1.0, -6.0], [float("nan"), 0.0]]])
    rot = torch.tensor([[0.0, -1.0], [1.0, 0.0]])
    future = local @ rot.T + poses[:, None, :2]  # the same points in the ego frame
    moved, off = grid_border_future(future, poses, grid)
    assert off.tolist() == [[False, True, True, False]]
    assert torch.equal(moved[0, 0], future[0, 0]) and moved[0, 3, 0].isnan()
    back = world_to_actor(poses, moved)[0]
    assert back[1].tolist() == pytest.approx([1.5, 0.0], abs=1e-5)  # the border cell ahead
    assert back[2].tolist() == pytest.approx([-0.25, -1.5], abs=1e-5)  # same direction
    logits = torch.zeros(1, 4, 4, 4, requires_grad=True)
    nll, applies = CategoricalMotion(logits, grid).loss_world(moved, poses)
    assert applies.tolist() == [[True, True, True, False]]  # off-grid targets now apply
    motion_nll_loss(nll, applies).backward()
    assert logits.grad[0, 1, 2, 3] < 0  # row y = 0 (2), col x = 1.5 (3): mass pushed there
