"""Scheduled sampling: the paper's schedule values and the per-frame draw."""

import pytest
import torch

from pedpnp.training.curriculum import Curriculum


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


@pytest.mark.parametrize("total", [80, 240, 800, 60_000])
def test_fitted_schedule_reaches_the_floor_at_its_fraction(total):
    c = Curriculum(fit_fraction=0.7).fitted(total)
    assert c.warmup_steps == 2 * c.step_every  # the paper's 10k : 5k proportion
    assert c.floor_step <= 0.7 * total < c.floor_step + c.step_every + 2 * 10  # within a step
    assert c.gt_share(c.floor_step) == 0.0 and c.gt_share(c.floor_step - 1) > 0.0
    assert c.gt_share(total - 1) == 0.0  # the run ends on detections only
    assert c.gt_share(0) == 1.0


def test_fitting_leaves_fixed_and_constant_schedules_alone():
    fixed = Curriculum(warmup_steps=10_000, step_every=5_000)
    assert fixed.fitted(80) is fixed  # no fit_fraction: the paper's lengths
    gt_only = Curriculum(warmup_steps=0, drop=0.0, floor=1.0, fit_fraction=0.7)
    assert gt_only.fitted(80).gt_share(79) == 1.0
    none = Curriculum(warmup_steps=0, drop=0.0, start=0.0, floor=0.0, fit_fraction=0.7)
    assert none.fitted(80).gt_share(0) == 0.0


def test_bad_fit_and_box_choices_are_refused():
    with pytest.raises(ValueError, match="fit_fraction"):
        Curriculum(fit_fraction=0.0)
    with pytest.raises(ValueError, match=r"gt_boxes.*allowed: detectable, all"):
        Curriculum(gt_boxes="visible")
