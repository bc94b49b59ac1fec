"""MotionAtRecall and motion_errors against a brute-force Python loop; the recall threshold."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from pedpnp.core.geometry import BEVGrid
from pedpnp.metrics import MotionAtRecall, motion_errors, recall_threshold
from pedpnp.metrics.motion import onto_grid

GRID = BEVGrid.centred(6, 8, 0.5, offset_x=0.5)  # x in [-1.5, 2.5), y in [-1.5, 1.5)
T = 3
KEYS = ("nll", "expected_rmse", "argmax_rmse", "min_rmse", "mean_dist", "stationary_dist")


def border_point(x: float, y: float) -> tuple[float, float]:
    """The point of the segment origin -> (x, y) where it crosses the centre line of GRID's
    outermost ring of cells, by bisection on the scale (the rule of ``onto_grid``)."""
    half = GRID.resolution / 2

    def ok(s: float) -> bool:
        return (GRID.x_min + half <= s * x <= GRID.x_max - half
                and GRID.y_min + half <= s * y <= GRID.y_max - half)  # fmt: skip

    lo, hi = 0.0, 1.0
    for _ in range(80):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if ok(mid) else (lo, mid)
    return lo * x, lo * y


def ref_errors(p: np.ndarray, truth: tuple[float, float], top_m: int) -> dict[str, float]:
    """One actor, one step, cell by cell: p is (h, w) over GRID; row <-> y, col <-> x."""
    h, w = p.shape
    cells = []
    for r in range(h):
        for c in range(w):
            cx = GRID.x_min + (c + 0.5) * GRID.resolution
            cy = GRID.y_min + (r + 0.5) * GRID.resolution
            cells.append((p[r, c], math.hypot(cx - truth[0], cy - truth[1]), r * w + c))
    x, y = truth
    inside = GRID.x_min <= x < GRID.x_max and GRID.y_min <= y < GRID.y_max
    if not inside:
        x, y = border_point(x, y)
    r, c = int((y - GRID.y_min) // GRID.resolution), int((x - GRID.x_min) // GRID.resolution)
    nll = -math.log(max(p[r, c], 1e-30))
    mass = sum(q for q, _, _ in cells)
    mx = sum(
        p[r, c] * (GRID.x_min + (c + 0.5) * GRID.resolution) for r in range(h) for c in range(w)
    )
    my = sum(
        p[r, c] * (GRID.y_min + (r + 0.5) * GRID.resolution) for r in range(h) for c in range(w)
    )
    ranked = sorted(cells, key=lambda e: (-e[0], e[2]))
    return {
        "nll": nll,
        "expected_rmse": sum(q * d for q, d, _ in cells) / mass,
        "argmax_rmse": ranked[0][1],
        "min_rmse": min(d for _, d, _ in ranked[:top_m]),
        "mean_dist": math.hypot(mx / mass - truth[0], my / mass - truth[1]),
        "stationary_dist": math.hypot(*truth),
        "inside": inside,
    }


def _random(seed: int, n: int):
    g = torch.Generator().manual_seed(seed)
    pmf = torch.softmax(3 * torch.randn(n, T, 48, generator=g, dtype=torch.float64), -1)
    pmf = pmf.reshape(n, T, 6, 8)
    targets = torch.rand(n, T, 2, generator=g, dtype=torch.float64) * torch.tensor([5.0, 4.0])
    targets -= torch.tensor([2.0, 2.0])  # some fall off the grid
    return pmf, targets


@pytest.mark.parametrize("top_m", [1, 5, 25, 100])
def test_motion_errors_against_loop(top_m: int) -> None:
    pmf, targets = _random(top_m, 6)
    pmf[0, 0] = 0.0
    pmf[0, 0, 2, 3] = pmf[0, 0, 4, 1] = 0.5  # a tie: the lower flat index wins argmax
    out = motion_errors(pmf, targets, GRID, top_m)
    assert out["inside"].any() and not out["inside"].all()
    for n in range(6):
        for t in range(T):
            want = ref_errors(pmf[n, t].numpy(), tuple(targets[n, t].tolist()), top_m)
            assert bool(out["inside"][n, t]) == want["inside"]
            for k in ("expected_rmse", "argmax_rmse", "min_rmse", "mean_dist", "stationary_dist"):
                assert out[k][n, t].item() == pytest.approx(want[k], abs=1e-9), (k, n, t)
            # off the grid: the NLL of the border cell in the truth's direction
            assert out["nll"][n, t].item() == pytest.approx(want["nll"], abs=1e-9)


def test_recall_threshold_hand_made() -> None:
    # 10 truths; true positives score 0.9, 0.8, 0.8, 0.7, 0.6, 0.5, 0.4 (7 of them).
    s = torch.tensor([0.9, 0.8, 0.8, 0.7, 0.6, 0.5, 0.4])
    assert recall_threshold(s, 10, 0.7) == pytest.approx(0.4)  # the 7th best
    assert recall_threshold(s, 10, 0.3) == pytest.approx(0.8)  # 3rd best; ties both pass
    assert recall_threshold(s, 10, 0.25) == pytest.approx(0.8)  # ceil(2.5) = 3
    assert math.isnan(recall_threshold(s, 11, 0.7))  # needs 8 TPs: never reached
    assert math.isnan(recall_threshold(s, 0, 0.7))
    assert recall_threshold(torch.tensor([1.0, 0.0]), 2, 1.0) == 0.0  # exact 0 / 1 scores


def _stream(seed: int):
    """Batches of 8 detections, about half TPs, and the brute-force inputs."""
    rng = np.random.default_rng(seed)
    batches = []
    for b in range(4):
        pmf, targets = _random(seed * 10 + b, 8)
        gt = torch.tensor(rng.permutation(12)[:8])
        gt[torch.tensor(rng.random(8) < 0.4)] = -1
        scores = torch.tensor(rng.random(8).round(2))  # ties
        valid = torch.tensor(rng.random((8, T)) < 0.85)
        batches.append((scores, gt, pmf, targets, valid, 12))
    return batches


def brute_force(batches, recall: float, top_m: int) -> dict:
    tps = []  # (score, [per-step dict or None])
    num_gt = 0
    for scores, gt, pmf, targets, valid, ng in batches:
        num_gt += ng
        for i in range(len(scores)):
            if gt[i] < 0:
                continue
            steps = []
            for t in range(T):
                e = ref_errors(pmf[i, t].numpy(), tuple(targets[i, t].tolist()), top_m)
                steps.append((bool(valid[i, t]), e))
            tps.append((float(scores[i]), steps))
    ranked = sorted((s for s, _ in tps), reverse=True)
    k = math.ceil(recall * num_gt)
    if k > len(ranked):
        return {"threshold": math.nan}
    tau = ranked[k - 1]
    out: dict = {"threshold": tau, "count": 0, "outside": 0, "pairs": 0, "outside_pairs": 0}
    pairs = {key: [[] for _ in range(T)] for key in KEYS}
    ade: dict[str, list[float]] = {"argmax_rmse": [], "mean_dist": [], "stationary_dist": []}
    for s, steps in tps:
        if s < tau:
            continue
        out["count"] += 1
        for key, per_actor in ade.items():  # ADE: per actor over its valid steps, then actors
            mine = [e[key] for v, e in steps if v]
            if mine:
                per_actor.append(float(np.mean(mine)))
        off = False
        for t, (v, e) in enumerate(steps):
            if v and not e["inside"]:
                off = True
                out["outside_pairs"] += 1
            if v:  # off-grid pairs are scored too
                out["pairs"] += 1
                for key in pairs:
                    pairs[key][t].append(e[key])
        out["outside"] += off
    for key, per in pairs.items():
        out[key] = float(np.mean([x for p in per for x in p]))
        out[f"{key}_per_step"] = [float(np.mean(p)) if p else math.nan for p in per]
    out["ade_argmax"], out["ade_mean"], out["ade_stationary"] = (
        float(np.mean(ade[k])) for k in ade
    )
    out["fde_argmax"] = out["argmax_rmse_per_step"][-1]
    out["fde_mean"] = out["mean_dist_per_step"][-1]
    out["fde_stationary"] = out["stationary_dist_per_step"][-1]
    return out


@pytest.mark.parametrize("recall", [0.2, 0.4])
def test_metric_against_brute_force(recall: float) -> None:
    batches = _stream(1)
    metric = MotionAtRecall(T, GRID, recall=recall, top_m=5)
    for b in batches:
        metric.update(*b)
    got = metric.compute()
    want = brute_force(batches, recall, 5)
    assert got["threshold"].item() == pytest.approx(want["threshold"])
    assert got["count"].item() == want["count"] and got["outside"].item() == want["outside"]
    assert want["outside"] > 0
    assert got["pairs"].item() == want["pairs"] == got["count_per_step"].sum().item()
    assert got["outside_pairs"].item() == want["outside_pairs"] > 0
    assert got["outside_pairs"].item() == got["outside_per_step"].sum().item()
    for key in (
        "ade_argmax",
        "ade_mean",
        "ade_stationary",
        "fde_argmax",
        "fde_mean",
        "fde_stationary",
    ):
        assert got[key].item() == pytest.approx(want[key], rel=1e-5), key
    # with invalid steps the per-actor ADE differs from the per-pair mean
    assert got["ade_argmax"].item() != pytest.approx(got["argmax_rmse"].item(), rel=1e-6)
    for key in KEYS:
        assert got[key].item() == pytest.approx(want[key], rel=1e-5), key
        np.testing.assert_allclose(got[f"{key}_per_step"].numpy(), want[f"{key}_per_step"],
                                   rtol=1e-5)  # fmt: skip
        assert got[f"{key}_final"].item() == pytest.approx(want[f"{key}_per_step"][-1], rel=1e-5)
    assert got["recall"].item() >= recall


def test_threshold_selects_true_positives_hand_made() -> None:
    # 4 truths, recall 0.5 -> 2 TPs needed: TPs score 0.9 (error 1 m) and 0.8 (error 3 m); the
    # 0.3 TP (error 10 m) is below the threshold, the 0.95 FP is never evaluated.
    grid = BEVGrid.centred(1, 41, 0.5)  # one row of cells along x
    pmf = torch.zeros(4, 1, 1, 41, dtype=torch.float64)
    pmf[..., 20] = 1.0  # all mass on the cell at x = 0
    targets = torch.tensor([[[1.0, 0.0]], [[3.0, 0.0]], [[10.0, 0.0]], [[0.0, 0.0]]])
    metric = MotionAtRecall(1, grid, recall=0.5)
    metric.update(torch.tensor([0.9, 0.8, 0.3, 0.95]), torch.tensor([0, 1, 2, -1]), pmf,
                  targets, torch.ones(4, 1, dtype=torch.bool), 4)  # fmt: skip
    out = metric.compute()
    assert out["threshold"].item() == pytest.approx(0.8)
    assert out["count"].item() == 2
    assert out["expected_rmse"].item() == pytest.approx(2.0)
    assert out["precision"].item() == pytest.approx(2 / 3)  # 0.95 FP, 0.9 and 0.8 TPs
    assert out["recall"].item() == pytest.approx(0.5)


def test_a_given_nll_replaces_the_pmf_read() -> None:
    # same two TPs as above; the head's own NLL (here 1 and 3 nats) is what gets averaged
    grid = BEVGrid.centred(1, 41, 0.5)
    pmf = torch.zeros(2, 1, 1, 41, dtype=torch.float64)
    pmf[..., 20] = 1.0
    targets = torch.tensor([[[0.0, 0.0]], [[0.2, 0.0]]])
    args = (torch.tensor([0.9, 0.8]), torch.tensor([0, 1]), pmf, targets,
            torch.ones(2, 1, dtype=torch.bool), 2)  # fmt: skip
    read, given = MotionAtRecall(1, grid, recall=1.0), MotionAtRecall(1, grid, recall=1.0)
    read.update(*args)
    given.update(*args, nll=torch.tensor([[1.0], [3.0]]))
    assert read.compute()["nll"].item() == pytest.approx(0.0)
    assert given.compute()["nll"].item() == pytest.approx(2.0)
    with pytest.raises(ValueError, match="nll"):
        given.update(*args, nll=torch.zeros(3, 1))


def test_empty_unreachable_and_nan() -> None:
    metric = MotionAtRecall(T, GRID)
    out = metric.compute()  # nothing at all
    assert math.isnan(out["threshold"].item()) and math.isnan(out["nll"].item())
    assert out["count"].item() == 0
    pmf, targets = _random(0, 2)
    metric.update(
        torch.tensor([0.5, 0.4]),
        torch.tensor([0, -1]),
        pmf,
        targets,
        torch.ones(2, T, dtype=torch.bool),
        5,
    )  # 1 TP of 5 truths: 20 % < 70 %
    out = metric.compute()
    assert math.isnan(out["threshold"].item()) and math.isnan(out["expected_rmse"].item())
    assert out["count"].item() == 0
    metric.update(torch.zeros(0), torch.zeros(0, dtype=torch.long), pmf[:0], targets[:0],
                  torch.zeros(0, T, dtype=torch.bool), 0)  # an empty batch  # fmt: skip
    bad = pmf.clone()
    bad[0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        metric.update(torch.tensor([0.5, 0.4]), torch.tensor([0, -1]), bad, targets,
                      torch.ones(2, T, dtype=torch.bool), 2)  # fmt: skip
    with pytest.raises(ValueError, match="NaN"):
        metric.update(torch.tensor([math.nan, 0.4]), torch.tensor([0, -1]), pmf, targets,
                      torch.ones(2, T, dtype=torch.bool), 2)  # fmt: skip


def test_merge_equals_single() -> None:
    batches = _stream(2)
    single, r0, r1 = (MotionAtRecall(T, GRID, recall=0.3) for _ in range(3))
    for i, b in enumerate(batches):
        single.update(*b)
        (r0 if i % 2 else r1).update(*b)
    r0.merge_state(r1)
    want, got = single.compute(), r0.compute()
    assert want["count"] > 0
    for k in want:
        torch.testing.assert_close(got[k], want[k], equal_nan=True, check_dtype=False)


def test_onto_grid_keeps_direction_and_lands_on_the_border_ring() -> None:
    grid = BEVGrid.centred(4, 4, 1.0)  # x, y in [-2, 2); ring centre line at +-1.5
    xy = torch.tensor([[0.3, -0.4], [6.0, 0.0], [3.0, 6.0], [-9.0, -9.0], [math.nan, 1.0]])
    got = onto_grid(xy, grid)
    assert got[0].tolist() == pytest.approx([0.3, -0.4])  # on the grid: unchanged
    assert got[1].tolist() == pytest.approx([1.5, 0.0])
    assert got[2].tolist() == pytest.approx([0.75, 1.5])  # same direction, y limits
    assert got[3].tolist() == pytest.approx([-1.5, -1.5])  # the corner cell
    assert math.isnan(got[4, 0].item())
    assert grid.contains(got[:4]).all()
    shifted = BEVGrid(1.0, 5.0, -2.0, 2.0, 1.0)  # the actor (origin) is behind the grid
    assert onto_grid(torch.tensor([[-3.0, 7.0]]), shifted)[0].tolist() == pytest.approx([1.5, 1.5])


def test_ignoring_fast_walkers_does_not_pay() -> None:
    # two TPs: a slow walker on the grid, a fast one 10 m ahead (off it). Forecast A puts all
    # its mass at the actor; forecast B splits it between the actor and the border cell ahead.
    grid = BEVGrid.centred(1, 9, 1.0)  # x in [-4.5, 4.5)
    targets = torch.tensor([[[0.2, 0.0]], [[10.0, 0.0]]])
    a = torch.zeros(2, 1, 1, 9, dtype=torch.float64)
    a[..., 4] = 1.0
    b = a.clone()
    b[..., 4], b[..., 8] = 0.5, 0.5
    res = {}
    for name, pmf in (("a", a), ("b", b)):
        metric = MotionAtRecall(1, grid, recall=1.0)
        metric.update(torch.tensor([0.9, 0.8]), torch.tensor([0, 1]), pmf, targets,
                      torch.ones(2, 1, dtype=torch.bool), 2)  # fmt: skip
        res[name] = metric.compute()
    for out in res.values():
        assert out["pairs"].item() == 2 and out["outside_pairs"].item() == 1
        assert out["outside"].item() == 1 and out["count"].item() == 2
    assert res["a"]["nll"].item() == pytest.approx(-math.log(1e-30) / 2)
    assert res["b"]["nll"].item() == pytest.approx(math.log(2))
    # distances are to the true position (10 m), not to the border
    assert res["a"]["expected_rmse"].item() == pytest.approx((0.2 + 10.0) / 2)
    assert res["b"]["argmax_rmse"].item() == pytest.approx((0.2 + 10.0) / 2)  # tie: cell 4


def test_reference_is_scored_on_the_same_pairs() -> None:
    batches = _stream(3)
    metric = MotionAtRecall(T, GRID, recall=0.3, top_m=5)
    for scores, gt, pmf, targets, valid, ng in batches:
        metric.update(scores, gt, pmf, targets, valid, ng, reference=pmf)  # reference == model
    out = metric.compute()
    for key in ("nll", "expected_rmse", "argmax_rmse", "min_rmse", "count", "outside", "pairs"):
        torch.testing.assert_close(out[f"reference_{key}"], out[key], check_dtype=False)
    none = MotionAtRecall(T, GRID, recall=0.3, top_m=5)
    for b in batches:
        none.update(*b)
    got = none.compute()
    assert math.isnan(got["reference_nll"].item()) and got["reference_pairs"].item() == 0
    assert got["reference_count"].item() == 0 and got["count"].item() == out["count"].item()
    with pytest.raises(ValueError, match="reference"):
        scores, gt, pmf, targets, valid, ng = batches[0]
        none.update(scores, gt, pmf, targets, valid, ng, reference=pmf[:, :1])
