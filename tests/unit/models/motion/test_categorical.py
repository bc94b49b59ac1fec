"""Categorical motion: a normalised pmf per (actor, step), its moments against a brute-force sum
over the grid, the cell NLL, and GridMotion's masked loss."""

import math

import pytest
import torch

from pedpnp.core.geometry import BEVGrid
from pedpnp.models.motion.categorical import CategoricalMotion, GridMotion, steps_mask

GRID = BEVGrid.centred(6, 8, 0.5)  # rectangular, so rows and columns cannot be swapped


def random_motion(n: int = 3, t: int = 2, seed: int = 0) -> CategoricalMotion:
    g = torch.Generator().manual_seed(seed)
    logits = torch.randn(n, t, *GRID.shape, generator=g, dtype=torch.float64) * 2
    return CategoricalMotion(logits, GRID)


def test_pmf_sums_to_one_per_actor_and_step():
    motion = random_motion()
    pmf = motion.pmf()
    assert pmf.shape == (3, 2, 6, 8) and (pmf > 0).all()
    torch.testing.assert_close(pmf.sum((-2, -1)), torch.ones(3, 2, dtype=torch.float64))
    torch.testing.assert_close(motion.log_pmf().exp(), pmf)


def test_expected_position_matches_a_brute_force_sum_over_the_grid():
    motion = random_motion()
    centres = GRID.cell_centres(torch.device("cpu")).double()  # (h, w, 2)
    got = (motion.pmf()[..., None] * centres).sum((-3, -2))  # (N, T, 2)
    for n in range(3):
        for t in range(2):
            z = sum(math.exp(v) for v in motion.logits[n, t].flatten().tolist())
            want = [0.0, 0.0]
            for r in range(GRID.shape[0]):
                for c in range(GRID.shape[1]):
                    p = math.exp(motion.logits[n, t, r, c].item()) / z
                    want[0] += p * (GRID.x_min + (c + 0.5) * GRID.resolution)
                    want[1] += p * (GRID.y_min + (r + 0.5) * GRID.resolution)
            assert got[n, t].tolist() == pytest.approx(want, rel=1e-9, abs=1e-12)


def test_nll_reads_the_targets_cell_and_is_zero_off_the_grid():
    motion = random_motion(n=1)
    targets = torch.tensor([[[1.1, -0.3], [5.0, 0.0]]], dtype=torch.float64)  # 2nd: off the grid
    nll, inside = motion.nll(targets)
    assert inside.tolist() == [[True, False]]
    r, c = GRID.pixel_index(targets[0, 0])
    assert nll[0, 0].item() == pytest.approx(-math.log(motion.pmf()[0, 0, r, c].item()))
    assert nll[0, 1] == 0
    poses = torch.tensor(
        [[2.0, 1.0, math.pi / 2]], dtype=torch.float64
    )  # world = pose + R(90) local
    world = torch.stack([2.0 - targets[..., 1], 1.0 + targets[..., 0]], -1)
    nll_w, inside_w = motion.nll_world(world, poses)
    torch.testing.assert_close(nll_w, nll)
    assert torch.equal(inside_w, inside)


def test_pmf_refuses_another_grid_and_logits_are_upcast():
    motion = CategoricalMotion(torch.zeros(1, 1, *GRID.shape, dtype=torch.bfloat16), GRID)
    assert motion.logits.dtype == torch.float32
    torch.testing.assert_close(motion.pmf(GRID).sum(), torch.tensor(1.0))
    with pytest.raises(ValueError, match="pmf on"):
        motion.pmf(BEVGrid.centred(4, 4, 0.5))


def test_grid_motion_loss_masks_missing_invalid_and_off_grid_steps():
    logits = random_motion(n=1, t=4).logits
    motion = GridMotion(logits, GRID)
    assert torch.equal(motion.pmf(subsample=7), CategoricalMotion(logits, GRID).pmf())
    future = torch.tensor([[[0.2, 0.1], [float("nan"), 0.0], [9.0, 0.0], [-0.6, 0.4]]])
    valid = torch.tensor([[True, True, True, False]])
    loss, applies = motion.loss_world(future, torch.zeros(1, 3), valid)
    assert applies.tolist() == [[True, False, False, False]]
    assert loss[0, 0] > 0 and (loss[0, 1:] == 0).all()
    assert steps_mask(future, None).tolist() == [[True, False, True, True]]
