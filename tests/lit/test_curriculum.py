"""Scheduled sampling: the paper's schedule values and the per-frame draw."""

import pytest
import torch

from pedpnp.lit.curriculum import Curriculum


def test_paper_schedule_values():
    c = Curriculum(warmup_steps=10_000, step_every=5_000, drop=0.1, floor=0.0)
    expected = {0: 1.0, 9_999: 1.0, 10_000: 0.9, 14_999: 0.9, 15_000: 0.8, 50_000: 0.1}
    for step, share in expected.items():
        assert c.gt_share(step) == pytest.approx(share), step
    assert c.gt_share(55_000) == pytest.approx(0.0)
    assert c.gt_share(10**7) == 0.0  # never below the floor


def test_constant_curricula_and_draw_rate():
    assert Curriculum(warmup_steps=0, drop=0.0, floor=1.0).draw(123, 5).all()
    assert not Curriculum(warmup_steps=0, drop=0.0, start=0.0, floor=0.0).draw(0, 5).any()
    half = Curriculum(warmup_steps=0, step_every=1, drop=0.5, floor=0.5)
    draws = half.draw(10, 20_000, torch.Generator().manual_seed(0))
    assert abs(draws.float().mean().item() - 0.5) < 0.02


def test_bad_schedule_is_refused():
    with pytest.raises(ValueError, match="floor"):
        Curriculum(floor=0.5, start=0.2)
    with pytest.raises(ValueError, match="step_every"):
        Curriculum(step_every=0)
