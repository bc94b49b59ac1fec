"""The evidence below the operating point: disc kernels, spreading, the noisy-or fusion."""

from __future__ import annotations

import math

import pytest
import torch

from pedpnp.models.evidence import disc_kernels, fuse, step_radii, subthreshold_evidence


def brute_disc(radius: float, reach: int) -> torch.Tensor:
    """The disc of ``radius`` cells on a ``(2 reach + 1)^2`` patch, by a loop over cells."""
    k = 2 * reach + 1
    out = torch.zeros(k, k, dtype=torch.float64)
    for i in range(k):
        for j in range(k):
            if (i - reach) ** 2 + (j - reach) ** 2 <= radius**2:
                out[i, j] = 1.0
    return out / out.sum()


@pytest.mark.parametrize("radii", [[0.0], [0.5, 1.0, 1.5, 2.9], [3.0, 0.2]])
def test_disc_kernels_match_a_loop_over_cells_and_sum_to_one(radii: list[float]) -> None:
    kernels = disc_kernels(radii)
    reach = math.ceil(max(radii))
    assert kernels.shape == (len(radii), 1, 2 * reach + 1, 2 * reach + 1)
    for t, r in enumerate(radii):
        torch.testing.assert_close(kernels[t, 0].double(), brute_disc(r, reach))


def test_disc_kernels_refuse_negative_or_nan_radii() -> None:
    with pytest.raises(ValueError, match="radii"):
        disc_kernels([1.0, -0.5])
    with pytest.raises(ValueError, match="radii"):
        disc_kernels([math.nan])


def test_step_radii_grow_with_the_step() -> None:
    assert step_radii(1.4, 3, 0.5, 1.0) == pytest.approx([0.7, 1.4, 2.1])
    assert step_radii(1.0, 2, 0.5, 0.25) == pytest.approx([2.0, 4.0])


def logit(p: float) -> float:
    return math.log(p / (1 - p))


def test_evidence_keeps_only_cells_below_the_threshold_and_spreads_them_in_place() -> None:
    logits = torch.full((1, 9, 9), -30.0)  # p ~ 1e-13
    logits[0, 4, 4] = logit(0.3)  # below the cut: evidence
    logits[0, 0, 8] = logit(0.9)  # a kept detection's cell: not evidence
    ev = subthreshold_evidence(logits, threshold=0.5, radii=[0.0, 1.0])
    assert ev.shape == (1, 2, 9, 9)
    # step 0 (radius 0): the probability itself at its own cell, nothing at the kept one
    assert ev[0, 0, 4, 4] == pytest.approx(0.3, abs=1e-5)
    assert float(ev[0, 0, 0, 8]) < 1e-12
    # step 1 (radius 1): the 5-cell cross around (4, 4), 0.3 / 5 each, mass preserved
    cross = [(4, 4), (3, 4), (5, 4), (4, 3), (4, 5)]
    for i, j in cross:
        assert ev[0, 1, i, j] == pytest.approx(0.06, abs=1e-5)
    assert ev[0, 1, 3, 3] == pytest.approx(0.0, abs=1e-5)
    assert float(ev[0, 1].sum()) == pytest.approx(float(ev[0, 0].sum()), rel=1e-5)


def test_evidence_of_each_frame_stays_in_its_frame() -> None:
    logits = torch.full((2, 5, 5), logit(1e-6))
    logits[1, 2, 2] = logit(0.2)
    ev = subthreshold_evidence(logits, 0.5, [1.0])
    assert float(ev[0].max()) < 1e-5
    assert float(ev[1].sum()) == pytest.approx(0.2, rel=1e-3)


def test_evidence_refuses_a_map_with_channels() -> None:
    with pytest.raises(ValueError, match=r"\(B, H, W\)"):
        subthreshold_evidence(torch.zeros(1, 1, 4, 4), 0.5, [1.0])


def test_fuse_is_a_noisy_or_that_never_lowers_p_agg() -> None:
    g = torch.Generator().manual_seed(0)
    agg = torch.rand(2, 3, 4, 4, generator=g)
    ev = torch.rand(2, 3, 4, 4, generator=g)
    torch.testing.assert_close(fuse(agg, ev, 0.0), agg)
    fused = fuse(agg, ev, 0.5)
    torch.testing.assert_close(fused, 1 - (1 - agg) * (1 - 0.5 * ev))
    assert bool((fused >= agg - 1e-7).all()) and bool((fused <= 1).all())
    assert bool((fuse(agg, ev, 1e6) == 1).all())  # w E clamped at 1


def test_fuse_refuses_a_bad_weight_or_shape() -> None:
    agg = torch.zeros(1, 2, 3, 3)
    with pytest.raises(ValueError, match="weight"):
        fuse(agg, agg, -1.0)
    with pytest.raises(ValueError, match="evidence"):
        fuse(agg, torch.zeros(1, 2, 3, 4), 1.0)
