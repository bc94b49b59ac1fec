"""OccupancyCalibration against a brute-force numpy reliability diagram."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from pedpnp.metrics import OccupancyCalibration


def brute_force(probs: np.ndarray, target: np.ndarray, nb: int) -> tuple[float, float]:
    """Loop over bins with explicit edges: [k/nb, (k+1)/nb), the last bin closed at 1."""
    p, y = probs.reshape(-1).astype(np.float64), target.reshape(-1).astype(np.float64)
    gaps = []
    for k in range(nb):
        lo, hi = k / nb, (k + 1) / nb
        sel = (p >= lo) & ((p < hi) if k < nb - 1 else (p <= 1.0))
        if sel.any():
            gaps.append(abs(y[sel].mean() - p[sel].mean()))
    if not gaps:
        return math.nan, math.nan
    return 100 * float(np.mean(gaps)), 100 * float(np.max(gaps))


def _data(seed, B=2, T=3, H=20, W=20):
    g = torch.Generator().manual_seed(seed)
    probs = torch.rand(B, T, H, W, generator=g, dtype=torch.float64) ** 2
    target = torch.rand(B, T, H, W, generator=g, dtype=torch.float64) < probs * 0.8
    return probs, target


@pytest.mark.parametrize("nb", [1, 7, 10, 15])
def test_against_brute_force_pooled_and_per_step(nb: int) -> None:
    probs, target = _data(nb)
    probs[0, 0, 0, :6] = torch.tensor([0.0, 1.0, 1.0, 0.5, 0.3, 0.7])  # edges and exact 0/1
    metric = OccupancyCalibration(3, nb)
    metric.update(probs[:1], target[:1])
    metric.update(probs[1:], target[1:])
    out = metric.compute()
    ace, mce = brute_force(probs.numpy(), target.numpy(), nb)
    assert out["ace"].item() == pytest.approx(ace, abs=1e-9)
    assert out["mce"].item() == pytest.approx(mce, abs=1e-9)
    for t in range(3):
        a, m = brute_force(probs[:, t].numpy(), target[:, t].numpy(), nb)
        assert out["ace_per_step"][t].item() == pytest.approx(a, abs=1e-9)
        assert out["mce_per_step"][t].item() == pytest.approx(m, abs=1e-9)
    assert out["ace_final"].item() == pytest.approx(out["ace_per_step"][-1].item())
    assert int(out["bin_count"].sum()) == probs.numel()


def test_unweighted_mean_over_non_empty_bins_by_hand() -> None:
    # Bin [0, .5): 3 pixels at 0.1, one occupied -> |1/3 - 0.1|; bin [.5, 1]: 1 pixel at 1.0,
    # occupied -> 0. Unweighted mean: (0.2333 + 0) / 2; a pixel-weighted mean would be 0.175.
    probs = torch.tensor([0.1, 0.1, 0.1, 1.0]).reshape(1, 1, 2, 2)
    target = torch.tensor([1, 0, 0, 1]).reshape(1, 1, 2, 2)
    metric = OccupancyCalibration(1, 2)
    metric.update(probs, target)
    out = metric.compute()
    assert out["ace"].item() == pytest.approx(100 * (1 / 3 - 0.1) / 2)
    assert out["mce"].item() == pytest.approx(100 * (1 / 3 - 0.1))
    assert out["bin_count"].tolist() == [3, 1]


def test_valid_mask_empty_nan_and_range() -> None:
    probs, target = _data(3)
    mask = torch.zeros(2, 1, 20, 20, dtype=torch.bool)
    mask[:, :, :5] = True
    metric = OccupancyCalibration(3, 10)
    metric.update(probs, target, mask)
    ace, _ = brute_force(probs[:, :, :5].numpy(), target[:, :, :5].numpy(), 10)
    assert metric.compute()["ace"].item() == pytest.approx(ace, abs=1e-9)
    empty = OccupancyCalibration(3, 10)
    empty.update(probs[:0], target[:0])
    out = empty.compute()
    assert math.isnan(out["ace"].item()) and math.isnan(out["mce"].item())
    bad = probs.clone()
    bad[0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        metric.update(bad, target)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        metric.update(probs * 1.5 + 0.01, target)


def test_states_are_sums_and_memory_is_constant() -> None:
    metric = OccupancyCalibration(3, 10)
    for name, fx in metric._reductions.items():
        assert fx is not None, name
    sizes = {k: getattr(metric, k).numel() for k in ("count", "pos", "conf_sum")}
    for seed in range(3):
        metric.update(*_data(seed))
    assert {k: getattr(metric, k).numel() for k in sizes} == sizes == dict.fromkeys(sizes, 30)
