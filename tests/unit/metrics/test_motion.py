"""MotionNLL on hand values."""

from __future__ import annotations

import math

import pytest
import torch

from pedpnp.metrics import MotionNLL

NAN = float("nan")


def test_means_on_hand_values_and_valid_mask() -> None:
    metric = MotionNLL(num_steps=3)
    nll = torch.tensor([[1.0, 2.0, 3.0], [5.0, NAN, math.inf], [100.0, 100.0, 100.0]])
    valid = torch.tensor([[True, True, True], [True, False, False], [False, False, False]])
    metric.update(nll, valid)
    metric.update(torch.tensor([[3.0, 4.0, 7.0]]), torch.tensor([[False, True, True]]))
    out = metric.compute()
    # Valid pairs: step 0 {1, 5}, step 1 {2, 4}, step 2 {3, 7}.
    assert out["nll_per_step"].tolist() == [3.0, 3.0, 5.0]
    assert out["nll"].item() == pytest.approx((1 + 5 + 2 + 4 + 3 + 7) / 6)
    assert out["nll_final"].item() == 5.0
    assert out["count"].item() == 3  # the all-invalid actor is not counted


def test_all_valid_default_and_pair_weighting() -> None:
    metric = MotionNLL(num_steps=2)
    metric.update(torch.tensor([[1.0, 3.0], [2.0, 6.0]]))
    metric.update(torch.tensor([[10.0, 20.0]]), torch.tensor([[True, False]]))
    out = metric.compute()
    assert out["nll_per_step"].tolist() == [13 / 3, 4.5]
    # The overall mean weights (actor, step) pairs, not per-step means: 22 / 5, not mean(13/3, 4.5).
    assert out["nll"].item() == pytest.approx(22 / 5)
    assert out["count"].item() == 3


def test_empty_is_nan_with_zero_count() -> None:
    metric = MotionNLL(num_steps=2)
    metric.update(torch.zeros(0, 2), torch.zeros(0, 2, dtype=torch.bool))
    out = metric.compute()
    assert math.isnan(out["nll"].item()) and math.isnan(out["nll_final"].item())
    assert torch.isnan(out["nll_per_step"]).all()
    assert out["count"].item() == 0
    metric.update(torch.tensor([[1.0, 2.0]]), torch.tensor([[True, False]]))
    out = metric.compute()
    assert out["nll"].item() == 1.0 and math.isnan(out["nll_final"].item())
    with pytest.raises(ValueError):
        metric.update(torch.zeros(1, 3))


def test_states_reduce_across_ranks() -> None:
    g = torch.Generator().manual_seed(0)
    batches = [
        (torch.rand(5, 4, generator=g), torch.rand(5, 4, generator=g) < 0.6) for _ in range(4)
    ]
    single, r0, r1, merged = (MotionNLL(4) for _ in range(4))
    for i, (n, v) in enumerate(batches):
        single.update(n, v)
        (r0 if i < 1 else r1).update(n, v)
    sim = MotionNLL(4)
    for name, fx in sim._reductions.items():
        assert fx is not None
        setattr(sim, name, fx(torch.stack([getattr(r0, name), getattr(r1, name)])))
    merged.merge_state(r0)
    merged.merge_state(r1)
    want = single.compute()
    for got in (sim.compute(), merged.compute()):
        for k in want:
            torch.testing.assert_close(got[k], want[k], equal_nan=True)
    assert r0.compute()["count"] != want["count"]


def test_off_grid_pairs_are_counted_and_averaged() -> None:
    metric = MotionNLL(num_steps=2)
    nll = torch.tensor([[1.0, 9.0], [2.0, 4.0]])
    valid = torch.tensor([[True, True], [True, False]])
    outside = torch.tensor([[False, True], [True, True]])  # (1, 1) is invalid: not counted
    metric.update(nll, valid, outside)
    out = metric.compute()
    assert out["nll"].item() == pytest.approx(4.0)  # the off-grid pairs are in the mean
    assert out["pairs"].item() == 3 and out["outside_pairs"].item() == 2
    assert out["count"].item() == 2 and out["outside"].item() == 2
