"""Sample motion: the KDE's cell NLL is its kernels' mixture, and reads the pmf in the bulk."""

import math

import pytest
import torch

from pedpnp.core.geometry import BEVGrid
from pedpnp.models.motion.samples import SampleMotion

GRID = BEVGrid.centred(16, 16, 0.5)


def test_kde_nll_is_its_kernels_mixture_and_reads_the_pmf_in_the_bulk():
    g = torch.Generator().manual_seed(0)
    samples = torch.randn(2, 30, 1, 2, generator=g, dtype=torch.float64) * 0.8  # (N, S, T, 2)
    motion = SampleMotion(samples, GRID)
    targets = torch.tensor([[[0.3, -0.2]], [[0.0, 0.4]]], dtype=torch.float64)
    nll, inside = motion.nll(targets)
    pmf = motion.pmf()
    for n in range(2):
        r, c = GRID.pixel_index(targets[n, 0])
        assert nll[n, 0].item() == pytest.approx(-math.log(pmf[n, 0, r, c].item()), rel=1e-6)
    off, inside = motion.nll(torch.tensor([[[50.0, 0.0]], [[0.0, 0.0]]], dtype=torch.float64))
    assert not inside[0, 0] and off[0, 0] == 0 and inside[1, 0]


def test_variety_loss_is_the_best_samples_error():
    # three samples of one actor, two steps; sample 1 is closest over the whole trajectory
    future = torch.tensor([[[1.0, 0.0], [2.0, 0.0]]])
    samples = torch.tensor(
        [[[[0.0, 0.0], [0.0, 0.0]], [[1.0, 0.5], [2.5, 0.0]], [[1.0, 0.0], [9.0, 0.0]]]]
    )
    motion = SampleMotion(samples, GRID)
    poses = torch.zeros(1, 3)  # the actor frame is the ego frame
    loss, applies = motion.loss_world(future, poses)
    torch.testing.assert_close(loss, torch.tensor([[0.25, 0.25]]))
    assert applies.all()
    future[0, 1] = float("nan")  # a missing step neither applies nor picks the sample
    loss, applies = motion.loss_world(future, poses)
    assert applies.tolist() == [[True, False]]
    torch.testing.assert_close(loss, torch.tensor([[0.0, 0.0]]))  # sample 2 matches step 0 exactly
