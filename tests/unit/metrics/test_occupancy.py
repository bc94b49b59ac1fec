"""OccupancyAP against scikit-learn's average_precision_score."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from sklearn.metrics import average_precision_score
from torch import Tensor

from pedpnp.metrics import OccupancyAP
from pedpnp.metrics._checks import logit_bin_edges, logit_bin_index

L = 16.0  # OccupancyAP's default logit_max


def _quantise(probs, nb: int, logit_max: float = L) -> torch.Tensor:
    """Reference bin index of OccupancyAP's logit grid, computed independently (numpy,
    ``log(p) - log1p(-p)``): ``floor((clip(logit p, -L, L) + L) * nb / (2 L))``, top ``nb - 1``."""
    p = np.asarray(probs, dtype=np.float64)
    with np.errstate(divide="ignore"):
        z = np.log(p) - np.log1p(-p)
    k = np.floor((np.clip(z, -logit_max, logit_max) + logit_max) * nb / (2 * logit_max))
    return torch.from_numpy(np.minimum(k, nb - 1))


def _bin_centres(k: torch.Tensor, nb: int) -> torch.Tensor:
    """Probabilities at the logit-space centres of bins ``k``: each alone in its bin, in order."""
    return torch.sigmoid(-L + (k.double() + 0.5) * (2 * L / nb))


def _confident(seed: int, case: str, shape=(4, 2, 128, 128)) -> tuple[torch.Tensor, torch.Tensor]:
    """A confident occupancy head: 1 % positives, negatives' logits U(-13, -9) or N(-11, 1),
    positives a few logits higher ("overlap": only one logit higher, with a wider spread), as
    float32 probabilities (a model's output)."""
    g = torch.Generator().manual_seed(seed)
    target = torch.rand(shape, generator=g) < 0.01
    noise = torch.randn(shape, generator=g)
    if case == "uniform":
        neg = -13 + 4 * torch.rand(shape, generator=g)
        pos = neg + 3 + 3 * torch.rand(shape, generator=g)
    elif case == "normal":
        neg, pos = -11 + noise, -7 + 1.5 * noise
    elif case == "overlap":
        neg, pos = -11 + noise, -10 + 1.5 * noise
    else:
        raise ValueError(case)
    return torch.sigmoid(torch.where(target, pos, neg).float()), target


def _data(seed: int, B=3, T=3, H=48, W=48, p=0.15):
    g = torch.Generator().manual_seed(seed)
    target = torch.rand(B, T, H, W, generator=g) < p
    logits = 1.5 * target.float() - 1.0 + torch.randn(B, T, H, W, generator=g)
    return torch.sigmoid(logits).double(), target


def _sk_per_step(probs, target, mask=None) -> np.ndarray:
    out = []
    for t in range(probs.shape[1]):
        s, y = probs[:, t].reshape(-1), target[:, t].reshape(-1)
        if mask is not None:
            m = torch.broadcast_to(mask, probs.shape)[:, t].reshape(-1)
            s, y = s[m], y[m]
        out.append(average_precision_score(y.numpy(), s.numpy()))
    return np.array(out)


def test_many_bins_match_sklearn_and_few_bins_do_not() -> None:
    """Inside a bin the ranking is lost (one tied threshold), so the binned AP is only close to the
    exact one when bins are narrow: 10000 logit bins (0.0032 wide) agree to 1e-3 on these
    moderate scores too (~3e-4 here); 11 bins (2.9 logits wide) are off by more than 1e-2."""
    probs, target = _data(0)
    want = _sk_per_step(probs, target)
    fine, coarse = OccupancyAP(3, 10000), OccupancyAP(3, 11)
    fine.update(probs, target)
    coarse.update(probs, target)
    out, out_coarse = fine.compute(), coarse.compute()
    np.testing.assert_allclose(out["ap_per_step"].numpy(), want, atol=1e-3)
    assert np.abs(out_coarse["ap_per_step"].numpy() - want).min() > 1e-2  # ~0.045 here
    assert out["avg_map"].item() == pytest.approx(want.mean(), abs=1e-3)
    assert out["final_map"].item() == pytest.approx(want[-1], abs=1e-3)
    assert out["ap_per_step"].shape == (3,)


@pytest.mark.parametrize("num_bins", [11, 257, 10000])
def test_binned_ap_is_exact_ap_of_quantised_scores(num_bins: int) -> None:
    probs, target = _data(1)
    probs[0, 0, 0, :4] = torch.tensor([0.0, 1.0, 1.0, 0.5])  # 0 / 1 land in the bottom / top bin
    probs[0, 1, 0, :2] = torch.tensor([1e-9, 1 - 1e-9])  # beyond +-L: clamped to the end bins
    metric = OccupancyAP(3, num_bins)
    metric.update(probs, target)
    quantised = _quantise(probs, num_bins)
    assert quantised.min() == 0 and quantised.max() == num_bins - 1
    want = _sk_per_step(quantised, target)
    np.testing.assert_allclose(metric.compute()["ap_per_step"].numpy(), want, atol=1e-9)
    assert metric.pos_hist.sum() + metric.neg_hist.sum() == probs.numel()
    assert metric.pos_hist.sum() == target.sum()


def test_accumulation_equals_single_update_and_valid_mask() -> None:
    probs, target = _data(2, B=6)
    mask = torch.rand(6, 1, 48, 48, generator=torch.Generator().manual_seed(3)) < 0.6
    one, many = OccupancyAP(3, 500), OccupancyAP(3, 500)
    one.update(probs, target, mask)
    for sl in (slice(0, 1), slice(1, 4), slice(4, 6)):
        many.update(probs[sl], target[sl], mask[sl])
    assert torch.equal(one.pos_hist, many.pos_hist) and torch.equal(one.neg_hist, many.neg_hist)
    a, b = one.compute(), many.compute()
    assert torch.equal(a["ap_per_step"], b["ap_per_step"])
    # The mask drops pixels: same as scikit-learn on the masked, quantised subset.
    quantised = _quantise(probs, 500)
    np.testing.assert_allclose(a["ap_per_step"].numpy(), _sk_per_step(quantised, target, mask),
                               atol=1e-9)  # fmt: skip
    unmasked = OccupancyAP(3, 500)
    unmasked.update(probs, target)
    assert not torch.allclose(unmasked.compute()["ap_per_step"], a["ap_per_step"])


def test_no_positive_step_is_undefined_and_perfect_is_one() -> None:
    probs, target = _data(4, T=2)
    target[:, 0] = False
    probs[:, 1] = target[:, 1].double() * 0.5 + 0.25  # positives 0.75, negatives 0.25
    metric = OccupancyAP(2, 100)
    metric.update(probs, target)
    out = metric.compute()
    assert math.isnan(out["ap_per_step"][0].item()) and out["ap_per_step"][1].item() == 1.0
    # the mean over the steps that have a positive
    assert out["avg_map"].item() == 1.0 and out["final_map"].item() == 1.0
    none = OccupancyAP(2, 100)
    none.update(probs, torch.zeros_like(target))
    got = none.compute()
    assert torch.isnan(got["ap_per_step"]).all() and got["avg_map"].isnan()
    assert OccupancyAP(2, 100).compute()["final_map"].isnan()  # nothing updated
    with pytest.raises(ValueError):
        metric.update(probs[:, :1], target[:, :1])


def test_states_reduce_across_ranks() -> None:
    probs, target = _data(5, B=4)
    single, r0, r1, merged = (OccupancyAP(3, 1000) for _ in range(4))
    single.update(probs, target)
    r0.update(probs[:1], target[:1])
    r1.update(probs[1:], target[1:])
    sim = OccupancyAP(3, 1000)
    for name, fx in sim._reductions.items():
        assert fx is not None
        setattr(sim, name, fx(torch.stack([getattr(r0, name), getattr(r1, name)])))
    merged.merge_state(r0)
    merged.merge_state(r1)
    want = single.compute()["ap_per_step"]
    assert torch.equal(sim.compute()["ap_per_step"], want)
    assert torch.equal(merged.compute()["ap_per_step"], want)
    assert not torch.equal(r0.compute()["ap_per_step"], want)


@pytest.mark.parametrize("case", ["random", "tied", "all_negative", "all_positive", "zero_one"])
def test_edge_cases_against_sklearn(case: str) -> None:
    """Binned AP on scores each alone in its bin equals sklearn exactly; the all-negative case is
    undefined: NaN (sklearn >= 1.3 returns 0 with a warning), all-positive is 1."""
    g = torch.Generator().manual_seed(7)
    nb = 128  # scores at logit-bin centres: distinct scores never share a bin, order is kept
    probs = _bin_centres(torch.randint(0, nb, (2, 2, 16, 16), generator=g), nb)
    target = torch.rand(2, 2, 16, 16, generator=g) < 0.3
    if case == "tied":
        probs = _bin_centres((probs * 4).floor() * 32, nb)  # four distinct values only
    elif case == "all_negative":
        target[:] = False
    elif case == "all_positive":
        target[:] = True
    elif case == "zero_one":
        probs = (probs > 0.5).double()  # only exactly 0 and 1
    metric = OccupancyAP(2, nb)
    metric.update(probs, target)
    got = metric.compute()["ap_per_step"].numpy()
    with pytest.warns(UserWarning) if case == "all_negative" else _NullContext():
        want = _sk_per_step(probs, target)
    if case == "all_negative":
        assert np.isnan(got).all() and want.tolist() == [0.0, 0.0]
    else:
        np.testing.assert_allclose(got, want, atol=1e-12)
    if case == "all_positive":
        assert got.tolist() == [1.0, 1.0]


class _NullContext:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def test_curves_match_sklearn_precision_recall_curve() -> None:
    from sklearn.metrics import precision_recall_curve

    probs, target = _data(8, T=2)
    nb = 50
    metric = OccupancyAP(2, nb)
    metric.update(probs, target)
    c = metric.curves()
    quantised = _quantise(probs, nb)  # bin indices as scores
    for t in range(2):
        p, r, thr = precision_recall_curve(target[:, t].reshape(-1), quantised[:, t].reshape(-1))
        k = thr.astype(int)  # sklearn's thresholds are the occupied bins
        np.testing.assert_allclose(c["precision"][t, k].numpy(), p[:-1], atol=1e-12)
        np.testing.assert_allclose(c["recall"][t, k].numpy(), r[:-1], atol=1e-12)
        # thresholds are probabilities: recall[k] is the share of positives with p >= thresholds[k]
        pos = np.sort(probs[:, t][target[:, t]].numpy())
        above = pos.size - np.searchsorted(pos, c["thresholds"].numpy(), side="left")
        np.testing.assert_allclose(c["recall"][t].numpy(), above / pos.size, atol=1e-12)
    assert c["recall"][:, 0].tolist() == [1.0, 1.0]  # threshold 0 predicts every pixel
    assert c["thresholds"][0].item() == 0.0
    # index 1: the lowest threshold above the bottom bin, sigmoid(-L + 2 L / nb) up to rounding
    assert c["thresholds"][1].item() == pytest.approx(1 / (1 + np.exp(L - 2 * L / nb)), rel=1e-12)
    assert c["thresholds"].shape == (nb,) and bool((c["thresholds"].diff() > 0).all())
    assert sorted(c) == ["num_neg", "num_pos", "precision", "recall", "thresholds"]


def test_nan_and_out_of_range_raise() -> None:
    probs, target = _data(9, T=2)
    metric = OccupancyAP(2, 100)
    bad = probs.clone()
    bad[0, 1, 3, 3] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        metric.update(bad, target)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        metric.update(probs - 0.5, target)
    assert metric.pos_hist.sum() == 0  # nothing was counted by the failed updates
    metric.update(probs[:0], target[:0])  # empty batch: no crash, AP undefined (NaN)
    assert metric.compute()["ap_per_step"].isnan().all()


CONFIDENT = [(case, seed) for case in ("uniform", "normal", "overlap") for seed in range(3)]


@pytest.mark.parametrize(("case", "seed"), CONFIDENT)
def test_confident_outputs_match_sklearn(case: str, seed: int) -> None:
    """A confident model (most pixels below 1e-4): the logit bins stay within 1e-3 of sklearn's
    exact AP (~1e-4 to 3e-4 here)."""
    probs, target = _confident(seed, case)
    assert (probs < 1e-4).double().mean() > 0.9
    metric = OccupancyAP(2)  # the default 10000 bins, logit_max 16
    metric.update(probs, target)
    got = metric.compute()["ap_per_step"].numpy()
    want = _sk_per_step(probs.double(), target)
    assert np.abs(got - want).max() < 1e-3


@pytest.mark.parametrize(("case", "seed"), CONFIDENT)
def test_equal_width_bins_fail_on_confident_outputs(case: str, seed: int) -> None:
    """Why the bins are in logit space: the former 10000 equal-width probability bins
    ``floor(p * 1e4)`` put nearly every pixel of a confident model into the first bin, and that AP
    was 2.5e-2 to 5e-2 low."""
    probs, target = _confident(seed, case)
    for t in range(2):
        s, y = probs[:, t].reshape(-1).double(), target[:, t].reshape(-1)
        old = average_precision_score(y.numpy(), torch.floor(s * 1e4).numpy())
        assert average_precision_score(y.numpy(), s.numpy()) - old > 1e-2


def test_logit_bin_edges_are_the_exact_lower_edges() -> None:
    for nb, logit_max in ((10000, L), (257, 12.0), (11, L), (1, L)):
        edges = logit_bin_edges(nb, logit_max)
        k = torch.arange(nb, dtype=torch.int32)
        assert edges.dtype == torch.float64 and edges[0] == 0.0
        assert bool((edges.diff() > 0).all())
        assert torch.equal(logit_bin_index(edges, nb, logit_max), k)  # an edge opens its bin
        below = torch.nextafter(edges[1:], torch.zeros(()).double())
        assert torch.equal(logit_bin_index(below, nb, logit_max), k[1:] - 1)  # 1 ulp lower: not
        want = torch.sigmoid(-logit_max + k[1:].double() * (2 * logit_max / nb))
        torch.testing.assert_close(edges[1:], want, rtol=1e-13, atol=0)
    # float32 scores bin by their exact value, like float64 ones
    p = torch.rand(10000, generator=torch.Generator().manual_seed(0)) ** 8
    assert torch.equal(logit_bin_index(p, 10000, L), logit_bin_index(p.double(), 10000, L))
    assert torch.equal(logit_bin_index(p, 10000, L), _quantise(p.double(), 10000).int())
    with pytest.raises(ValueError, match="logit_max"):
        OccupancyAP(2, 100, logit_max=40.0)


@pytest.mark.parametrize(
    "bad", [0.5, 2.0, -1.0, float("nan"), float("inf"), torch.tensor(2), torch.tensor(-1)]
)
def test_target_must_be_zero_one(bad) -> None:
    probs, target = _data(10, T=2)
    metric = OccupancyAP(2, 100)
    wrong = target.long() if isinstance(bad, Tensor) else target.double()
    wrong[0, 1, 2, 2] = bad
    with pytest.raises(ValueError, match=r"OccupancyAP: target must hold only 0 and 1"):
        metric.update(probs, wrong)
    assert metric.pos_hist.sum() + metric.neg_hist.sum() == 0  # nothing counted
    # bool, integer and float 0/1 targets are the same thing
    metric.update(probs, target)
    for ok in (target.long(), target.to(torch.uint8), target.float(), target.double()):
        m = OccupancyAP(2, 100)
        m.update(probs, ok)
        assert torch.equal(m.pos_hist, metric.pos_hist) and torch.equal(m.neg_hist, metric.neg_hist)


def test_max_recall_counts_only_cells_at_or_above_the_stated_probability() -> None:
    """A constant 1e-4 floor everywhere reaches recall 1 at the lowest bin edge (the former
    ``max_recall``) but 0 at 0.01; occupied cells at 0.5 count by their share."""
    g = torch.Generator().manual_seed(11)
    target = torch.rand(2, 2, 16, 16, generator=g) < 0.2
    floor = torch.full(target.shape, 1e-4)
    metric = OccupancyAP(2, 1000)  # recall_min_prob defaults to 0.01
    metric.update(floor, target)
    out = metric.compute()
    assert out["max_recall_per_step"].tolist() == [0.0, 0.0] and out["max_recall"].item() == 0.0
    assert metric.curves()["recall"][:, 1].tolist() == [1.0, 1.0]  # the old reading: 100 %
    # a share of the occupied cells at 0.5: a third at step 1, two thirds at step 2
    probs = floor.clone()
    lift = torch.rand(target.shape, generator=g)
    probs[:, 0][target[:, 0] & (lift[:, 0] < 1 / 3)] = 0.5
    probs[:, 1][target[:, 1] & (lift[:, 1] < 2 / 3)] = 0.5
    probs[~target & (lift < 0.5)] = 0.9  # empty cells above the threshold do not count
    share = [float((probs[:, t][target[:, t]] >= 0.01).double().mean()) for t in range(2)]
    assert 0.2 < share[0] < 0.45 and 0.55 < share[1] < 0.8
    m = OccupancyAP(2, 1000, recall_min_prob=0.01)
    m.update(probs, target)
    got = m.compute()
    np.testing.assert_allclose(got["max_recall_per_step"].numpy(), share, rtol=0, atol=1e-12)
    assert got["max_recall"].item() == pytest.approx(sum(share) / 2, abs=1e-12)


def test_max_recall_threshold_is_inclusive_masked_and_nan_without_positives() -> None:
    target = torch.zeros(1, 2, 1, 4, dtype=torch.bool)
    target[0, 0] = True  # step 2 has no occupied cell
    probs = torch.zeros(1, 2, 1, 4, dtype=torch.float64)
    probs[0, 0, 0] = torch.tensor([0.01, math.nextafter(0.01, 0.0), 0.3, 0.0], dtype=torch.float64)
    metric = OccupancyAP(2, 100, recall_min_prob=0.01)
    metric.update(probs, target)
    out = metric.compute()
    assert out["max_recall_per_step"][0].item() == 0.5  # 0.01 counts, one ulp below does not
    assert math.isnan(out["max_recall_per_step"][1].item()) and out["max_recall"].item() == 0.5
    masked = OccupancyAP(2, 100, recall_min_prob=0.01)
    mask = torch.tensor([True, True, False, True]).view(1, 1, 1, 4)
    masked.update(probs, target, mask)  # the 0.3 cell is not counted at all
    assert masked.compute()["max_recall_per_step"][0].item() == pytest.approx(1 / 3)
    # compared in float64: float32(0.01) is a hair below 0.01 and does not count
    single = OccupancyAP(2, 100, recall_min_prob=0.01)
    single.update(probs.float(), target)
    assert single.compute()["max_recall_per_step"][0].item() == 0.25
    for bad in (0.0, -0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match="recall_min_prob"):
            OccupancyAP(2, 100, recall_min_prob=bad)
