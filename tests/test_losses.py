"""Loss terms: hard-negative mining ratio, ignore labels, reductions."""

import torch

from pedpnp.losses import (
    LossWeights,
    detection_class_loss,
    hard_negative_mask,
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
