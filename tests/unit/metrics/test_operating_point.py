"""The operating point: the recall-point threshold and what a threshold reaches, by brute force."""

import math

import pytest
import torch

from pedpnp.metrics import OperatingPoint


def brute(scores, tp, num_gt, recall):
    """The largest score s with #{tp >= s} / num_gt >= recall, by trying every score."""
    best = math.nan
    for s in sorted(set(scores), reverse=True):
        if sum(1 for x, t in zip(scores, tp, strict=True) if t and x >= s) / num_gt >= recall:
            return s
    return best


@pytest.mark.parametrize("seed", range(5))
def test_threshold_and_rates_match_a_brute_force_search(seed):
    g = torch.Generator().manual_seed(seed)
    m = OperatingPoint(recall=0.7)
    scores_all, tp_all, n_all = [], [], 0
    for _ in range(3):
        d = int(torch.randint(5, 30, (1,), generator=g))
        scores = torch.rand(d, generator=g).round(decimals=2)  # ties included
        tp = torch.rand(d, generator=g) < 0.6
        n = int(tp.sum()) + int(torch.randint(0, 4, (1,), generator=g))  # some truths missed
        m.update(scores, tp, n)
        scores_all += scores.tolist()
        tp_all += tp.tolist()
        n_all += n
    want = brute(scores_all, tp_all, n_all, 0.7)
    got = m.compute()
    assert float(got["threshold"]) == pytest.approx(want, abs=1e-7)
    assert float(got["max_recall"]) == pytest.approx(sum(tp_all) / n_all)
    tau = 0.5
    kept = [t for s, t in zip(scores_all, tp_all, strict=True) if s >= tau]
    at = m.at(tau)
    assert at["recall"] == pytest.approx(sum(kept) / n_all)
    assert at["precision"] == pytest.approx(sum(kept) / len(kept))
    assert at["detections"] == len(kept)
    assert m.at(float(got["threshold"]))["recall"] >= 0.7


def test_unreached_recall_is_nan_not_a_moved_point():
    m = OperatingPoint(recall=0.7)
    m.update(torch.tensor([0.9, 0.8, 0.2]), torch.tensor([True, False, True]), 4)  # at most 50 %
    assert math.isnan(float(m.compute()["threshold"]))
    assert float(m.compute()["max_recall"]) == pytest.approx(0.5)
    empty = OperatingPoint()
    assert math.isnan(float(empty.compute()["threshold"]))
    assert math.isnan(empty.at(0.1)["recall"]) and math.isnan(empty.at(0.1)["precision"])


def test_bad_inputs_are_refused():
    with pytest.raises(ValueError, match="recall"):
        OperatingPoint(recall=0.0)
    m = OperatingPoint()
    with pytest.raises(ValueError, match="equal 1-D shapes"):
        m.update(torch.rand(3), torch.ones(2, dtype=torch.bool), 2)
    with pytest.raises(ValueError, match="NaN or Inf"):
        m.update(torch.tensor([float("nan")]), torch.ones(1, dtype=torch.bool), 1)
