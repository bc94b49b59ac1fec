"""MissedOccupancyAP and MissedRingControl against brute-force loops over cells and against
scikit-learn's AP; the control's fairness (a shift of the map) and the edge cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from sklearn.metrics import average_precision_score

from pedpnp.core.geometry import BEVGrid, rasterize_discs
from pedpnp.metrics import MissedCoverage, MissedOccupancyAP, MissedRingControl

GRID = BEVGrid(-4.0, 5.6, -3.2, 3.2, 0.8)  # 8 rows x 12 cols
RADIUS = 0.5
L = 16.0


def quantise(p: np.ndarray, nb: int) -> np.ndarray:
    """The logit bin of each score, computed independently of the metric (``log p - log1p(-p)``)."""
    with np.errstate(divide="ignore"):
        z = np.log(p) - np.log1p(-p)
    return np.minimum(np.floor((np.clip(z, -L, L) + L) * nb / (2 * L)), nb - 1)


def truths(g: torch.Generator, B: int, T: int, N: int):
    """``N`` truths (centres ``(N, T, 2)`` float64, a few off the grid, valid ``(N, T)``, frame
    ``(N,)``) and the occupancy target of all of them ``(B, T, H, W)``, as the data rasterises it."""
    lo = torch.tensor([GRID.x_min - 0.6, GRID.y_min - 0.6], dtype=torch.float64)
    span = torch.tensor([GRID.x_max - GRID.x_min + 1.2, GRID.y_max - GRID.y_min + 1.2]).double()
    centres = lo + torch.rand(N, T, 2, generator=g, dtype=torch.float64) * span
    valid = torch.rand(N, T, generator=g) < 0.85
    centres[~valid] = math.nan
    frame = torch.randint(0, B, (N,), generator=g)
    xy = np.nan_to_num(centres.numpy())  # the invalid steps are never read
    occ = np.stack(
        [
            rasterize_discs(xy[sel], valid.numpy()[sel], GRID, RADIUS)
            for sel in ((frame == b).numpy() for b in range(B))
        ]
    )
    return centres, valid, frame, torch.from_numpy(occ)


def brute_masks(occ: torch.Tensor, centres, valid, frame, missed):
    """Plain Python over every cell: positive (a missed truth's disc or centroid cell), negative
    (no truth's), excluded (the rest: detected truths' only)."""
    B, T, H, W = occ.shape
    pos = torch.zeros(B, T, H, W, dtype=torch.bool)
    any_truth = torch.zeros(B, T, H, W, dtype=torch.bool)
    for n in range(centres.shape[0]):
        for t in range(T):
            if not bool(valid[n, t]):
                continue
            x, y = float(centres[n, t, 0]), float(centres[n, t, 1])
            cr = math.floor((y - GRID.y_min) / GRID.resolution)
            cc = math.floor((x - GRID.x_min) / GRID.resolution)
            for r in range(H):
                for c in range(W):
                    cx = GRID.x_min + (c + 0.5) * GRID.resolution
                    cy = GRID.y_min + (r + 0.5) * GRID.resolution
                    if (cx - x) ** 2 + (cy - y) ** 2 <= RADIUS**2 or (r, c) == (cr, cc):
                        b = int(frame[n])
                        any_truth[b, t, r, c] = True
                        if bool(missed[n]):
                            pos[b, t, r, c] = True
    assert torch.equal(any_truth, occ.bool())  # the same rule as the target
    neg = ~any_truth
    return pos, neg, ~pos & ~neg


def sk_per_step(scores: np.ndarray, pos, keep) -> list[float]:
    out = []
    for t in range(scores.shape[1]):
        k = keep[:, t].numpy()
        y = pos[:, t].numpy()[k]
        out.append(average_precision_score(y, scores[:, t][k]) if y.any() else math.nan)
    return out


def random_maps(g: torch.Generator, shape, confident: bool, pos=None, neg=None) -> torch.Tensor:
    """Moderate scores (logits N(0, 2)), or confident ones: negatives near 1e-6, positives near
    1 - 1e-6, a few of each on the other side, the excluded cells anywhere."""
    if not confident:
        return torch.sigmoid(2 * torch.randn(shape, generator=g, dtype=torch.float64))
    noise = torch.randn(shape, generator=g, dtype=torch.float64)
    flip = torch.rand(shape, generator=g) < 0.05
    logit = torch.where(pos ^ flip, 13.8 + noise, -13.8 + noise)
    logit = torch.where(pos | neg, logit, 3 * noise)
    return torch.sigmoid(logit)


@pytest.mark.parametrize("confident", [False, True])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_missed_ap_against_brute_force_masks_and_sklearn(seed: int, confident: bool) -> None:
    g = torch.Generator().manual_seed(seed)
    B, T, N, nb = 3, 3, 14, 10000
    centres, valid, frame, occ = truths(g, B, T, N)
    missed = torch.rand(N, generator=g) < 0.5
    pos, neg, excluded = brute_masks(occ, centres, valid, frame, missed)
    assert pos.any() and excluded.any() and (~pos | occ.bool()).all()  # both sets exercised
    probs = random_maps(g, occ.shape, confident, pos, neg)
    metric = MissedOccupancyAP(T, GRID, RADIUS, nb)
    sel = missed.nonzero()[:, 0]
    metric.update(probs, occ, centres[sel], valid[sel], frame[sel])
    got, (mpos, mcounted) = (
        metric.compute(),
        metric.masks(occ, centres[sel], valid[sel], frame[sel]),
    )
    assert torch.equal(mpos, pos) and torch.equal(mcounted, pos | neg)
    keep = pos | neg
    want_q = sk_per_step(quantise(probs.numpy(), nb), pos, keep)  # exact on the binned scores
    np.testing.assert_allclose(got["ap_per_step"].numpy(), want_q, atol=1e-9)
    want = sk_per_step(probs.numpy(), pos, keep)  # and close to the exact AP
    np.testing.assert_allclose(got["ap_per_step"].numpy(), want, atol=1e-3)
    assert got["avg_map"].item() == pytest.approx(float(np.nanmean(want_q)), abs=1e-9)
    assert got["final_map"].item() == pytest.approx(want_q[-1], abs=1e-9)
    assert got["num_pos"].tolist() == pos.sum((0, 2, 3)).tolist()
    assert got["num_neg"].tolist() == neg.sum((0, 2, 3)).tolist()
    assert got["base_rate"].item() == pytest.approx(float(pos.sum() / keep.sum()))
    if confident:  # the scores really sit at 1e-6 and 1 - 1e-6
        assert (probs[neg] < 1e-5).float().mean() > 0.9 and (probs[pos] > 1 - 1e-5).any()


def test_excluded_cells_are_not_negatives() -> None:
    """P_agg-like map: the detected truths' cells at 0.9, the missed ones' at 0.5, empty cells at
    0.1. Leaving the detected cells out gives AP 1; counting them as negatives would not."""
    g = torch.Generator().manual_seed(4)
    B, T, N = 2, 2, 12
    centres, valid, frame, occ = truths(g, B, T, N)
    missed = torch.arange(N) % 3 == 0
    pos, _, excluded = brute_masks(occ, centres, valid, frame, missed)
    probs = torch.full(occ.shape, 0.1, dtype=torch.float64)
    probs[excluded] = 0.9
    probs[pos] = 0.5
    metric = MissedOccupancyAP(T, GRID, RADIUS, 1000)
    sel = missed.nonzero()[:, 0]
    metric.update(probs, occ, centres[sel], valid[sel], frame[sel])
    assert metric.compute()["ap_per_step"].tolist() == [1.0, 1.0]
    wrong = sk_per_step(probs.numpy(), pos, torch.ones_like(pos))  # excluded counted as negative
    assert max(wrong) < 0.8


def test_a_cell_of_a_missed_and_a_detected_truth_is_a_positive() -> None:
    grid = BEVGrid(0.0, 4.0, 0.0, 4.0, 1.0)
    centres = torch.tensor([[[1.4, 1.5]], [[1.6, 1.5]]], dtype=torch.float64)  # same cell (1, 1)
    valid = torch.ones(2, 1, dtype=torch.bool)
    occ = torch.from_numpy(rasterize_discs(centres.numpy(), valid.numpy(), grid, 0.3))[None]
    metric = MissedOccupancyAP(1, grid, 0.3, 100)
    probs = torch.full((1, 1, 4, 4), 0.2)
    probs[0, 0, 1, 1] = 0.7
    metric.update(probs, occ, centres[:1], valid[:1], torch.tensor([0]))
    out = metric.compute()
    assert out["num_pos"].item() == 1.0 and out["num_neg"].item() == 15.0
    assert out["ap_per_step"].item() == 1.0


@pytest.mark.filterwarnings("ignore:The ``compute`` method:UserWarning")
def test_missed_ap_is_nan_without_a_missed_truth() -> None:
    g = torch.Generator().manual_seed(5)
    centres, valid, frame, occ = truths(g, 2, 2, 6)
    probs = torch.rand(occ.shape, generator=g)
    none = MissedOccupancyAP(2, GRID, RADIUS, 100)
    none.update(probs, occ, centres[:0], valid[:0], frame[:0])  # nothing missed
    off = MissedOccupancyAP(2, GRID, RADIUS, 100)  # missed, but far off the grid
    off.update(probs, occ, centres[:2] + 50.0, valid[:2], frame[:2])
    for out in (none.compute(), off.compute(), MissedOccupancyAP(2, GRID, RADIUS, 100).compute()):
        assert torch.isnan(out["ap_per_step"]).all() and math.isnan(out["avg_map"].item())
        assert math.isnan(out["final_map"].item()) and out["num_pos"].sum() == 0
    assert none.compute()["base_rate"].item() == 0.0  # cells counted, no positive
    assert math.isnan(MissedOccupancyAP(2, GRID, RADIUS, 100).compute()["base_rate"].item())
    # a step without a positive is NaN while the other is a number
    one = centres[:1].clone()
    v = valid[:1].clone()
    v[0, 0], v[0, 1] = False, True
    one[0, 1] = torch.tensor([0.3, 0.1], dtype=torch.float64)
    part = MissedOccupancyAP(2, GRID, RADIUS, 100)
    part.update(probs, occ, one, v, frame[:1])
    ap = part.compute()["ap_per_step"]
    assert math.isnan(ap[0].item()) and 0 < ap[1].item() <= 1


@pytest.mark.filterwarnings("ignore:The ``compute`` method:UserWarning")  # states set by hand
@pytest.mark.parametrize("cls", ["ap", "ring"])
def test_states_sum_reduce_like_ddp(cls: str) -> None:
    g = torch.Generator().manual_seed(6)

    def make():
        if cls == "ap":
            return MissedOccupancyAP(2, GRID, RADIUS, 500)
        return MissedRingControl(2, GRID)

    single, r0, r1, merged, fresh = (make() for _ in range(5))
    for i in range(4):
        centres, valid, frame, occ = truths(g, 2, 2, 8)
        probs = torch.rand(occ.shape, generator=g, dtype=torch.float64)
        args = (probs, occ, centres[:4], valid[:4], frame[:4])
        if cls == "ring":
            args += (torch.rand(3, 2, generator=g).double() * 6 - 3, torch.tensor([0, 0, 1]))
        single.update(*args)
        (r0 if i % 2 else r1).update(*args)
    for name, fx in fresh._reductions.items():
        assert fx is not None  # every state reduces by sum
        setattr(fresh, name, fx(torch.stack([getattr(r0, name), getattr(r1, name)])))
    merged.merge_state(r0)
    merged.merge_state(r1)
    want = single.compute()
    for got in (fresh.compute(), merged.compute()):
        for k in want:
            torch.testing.assert_close(got[k], want[k], rtol=0, atol=1e-12, equal_nan=True)
    assert not torch.equal(r0.compute()[next(iter(want))], want[next(iter(want))])


# -- the unoccupied-ring control -------------------------------------------------------------


def brute_ring(probs, occ, centres, valid, frame, det_xy, det_batch, grid=GRID, half=0.5):
    """Plain Python: per counted pair, the mean over unoccupied cells whose distance to the
    nearest detection of the frame is within ``half`` a cell of the pedestrian's cell's."""
    _, T, H, W = probs.shape
    res = grid.resolution

    def dist(b: int, r: int, c: int) -> float:
        cx, cy = grid.x_min + (c + 0.5) * res, grid.y_min + (r + 0.5) * res
        ds = [
            math.sqrt((cx - float(det_xy[k, 0])) ** 2 + (cy - float(det_xy[k, 1])) ** 2)
            for k in range(det_xy.shape[0])
            if int(det_batch[k]) == b
        ]
        return min(ds) if ds else 0.0

    sums, counts = [0.0] * T, [0] * T
    for m in range(centres.shape[0]):
        b = int(frame[m])
        for t in range(T):
            if not bool(valid[m, t]):
                continue
            x, y = float(centres[m, t, 0]), float(centres[m, t, 1])
            if not (grid.x_min <= x < grid.x_max and grid.y_min <= y < grid.y_max):
                continue
            dp = dist(b, math.floor((y - grid.y_min) / res), math.floor((x - grid.x_min) / res))
            ring = [
                float(probs[b, t, r, c])
                for r in range(H)
                for c in range(W)
                if occ[b, t, r, c] == 0 and dp - half * res <= dist(b, r, c) <= dp + half * res
            ]
            if ring:
                sums[t] += sum(ring) / len(ring)
                counts[t] += 1
    per = [s / n if n else math.nan for s, n in zip(sums, counts, strict=True)]
    n = sum(counts)
    return {
        "mean_prob": sum(sums) / n if n else math.nan,
        "mean_prob_final": per[-1],
        "mean_prob_per_step": per,
        "count": float(n),
    }


def ring_case(g: torch.Generator, B: int = 3, T: int = 3, N: int = 16, D: int = 5):
    centres, valid, frame, occ = truths(g, B, T, N)
    probs = torch.rand(occ.shape, generator=g, dtype=torch.float64) * 0.7 + 0.1
    det_xy = torch.rand(D, 2, generator=g, dtype=torch.float64) * torch.tensor([9.6, 6.4]) - 3.2
    det_batch = torch.randint(0, B - 1, (D,), generator=g)  # the last frame has no detection
    sel = torch.arange(N) % 2 == 0
    return probs, occ, centres[sel], valid[sel], frame[sel], det_xy, det_batch


def assert_close_dict(got: dict, want: dict) -> None:
    assert set(got) == set(want)
    for k, v in want.items():
        g = got[k].reshape(-1).tolist()
        for a, b in zip(g, v if isinstance(v, list) else [v], strict=True):
            assert (math.isnan(a) and math.isnan(b)) or a == pytest.approx(b, abs=1e-12), k


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_ring_control_against_brute_force(seed: int) -> None:
    g = torch.Generator().manual_seed(seed)
    case = ring_case(g)
    metric = MissedRingControl(3, GRID)
    metric.update(*case)
    want = brute_ring(*case)
    assert want["count"] > 10
    assert_close_dict(metric.compute(), want)
    assert metric.compute()["mean_prob_per_step"].shape == (3,)
    # the frame without a detection reads every unoccupied cell of the step
    probs, occ, frame = case[0], case[1], case[4]
    mean, ok = metric.ring_means(*case)
    last = (frame == 2)[:, None] & ok
    assert last.any()
    m, t = (int(i) for i in last.nonzero()[0])
    free = occ[2, t] == 0
    assert mean[m, t].item() == pytest.approx(float(probs[2, t][free].mean()), abs=1e-12)


def test_ring_control_and_missed_mean_shift_together() -> None:
    """A constant added to the whole map raises the missed mean and its control by as much."""
    g = torch.Generator().manual_seed(8)
    probs, occ, centres, valid, frame, det_xy, det_batch = ring_case(g)
    means = {}
    for shift in (0.0, 0.15):
        cov, ring = MissedCoverage(3, GRID), MissedRingControl(3, GRID)
        cov.update(probs + shift, centres, valid, frame)
        ring.update(probs + shift, occ, centres, valid, frame, det_xy, det_batch)
        means[shift] = (cov.compute()["mean_prob"].item(), ring.compute()["mean_prob"].item())
    assert means[0.15][0] - means[0.0][0] == pytest.approx(0.15, abs=1e-12)
    assert means[0.15][1] - means[0.0][1] == pytest.approx(0.15, abs=1e-12)
    # a map high only on the missed pedestrians' cells raises the mean, not its control
    cells = MissedOccupancyAP(3, GRID, RADIUS).masks(occ, centres, valid, frame)[0]
    peaked = torch.where(cells, 0.95, probs)
    cov, ring = MissedCoverage(3, GRID), MissedRingControl(3, GRID)
    cov.update(peaked, centres, valid, frame)
    ring.update(peaked, occ, centres, valid, frame, det_xy, det_batch)
    assert cov.compute()["mean_prob"].item() > means[0.0][0] + 0.3
    assert ring.compute()["mean_prob"].item() == pytest.approx(means[0.0][1], abs=1e-12)


def test_ring_is_at_the_pedestrians_distance_from_the_nearest_detection() -> None:
    """Hand-made: one detection at a cell centre, the missed pedestrian two cells to its right;
    the ring holds the unoccupied cells whose centres lie 1.5 to 2.5 cells from it."""
    grid = BEVGrid(0.0, 7.0, 0.0, 7.0, 1.0)
    probs = torch.zeros(1, 1, 7, 7, dtype=torch.float64)
    rr, cc = torch.meshgrid(torch.arange(7), torch.arange(7), indexing="ij")
    d = torch.sqrt((rr - 3.0) ** 2 + (cc - 3.0) ** 2)  # distance from the detection's cell (3, 3)
    probs[0, 0] = torch.where((d >= 1.5) & (d <= 2.5), 0.6, 0.05)
    occ = torch.zeros(1, 1, 7, 7)
    occ[0, 0, 3, 5] = 1  # the pedestrian's own cell
    point = torch.tensor([[[5.5, 3.5]]], dtype=torch.float64)
    metric = MissedRingControl(1, grid)
    metric.update(probs, occ, point, torch.ones(1, 1, dtype=torch.bool), torch.tensor([0]),
                  torch.tensor([[3.5, 3.5]]), torch.tensor([0]))  # fmt: skip
    assert metric.compute()["mean_prob"].item() == pytest.approx(0.6)
    assert metric.compute()["count"].item() == 1.0


@pytest.mark.filterwarnings("ignore:The ``compute`` method:UserWarning")
def test_ring_control_nan_and_empty_ring() -> None:
    grid = BEVGrid(0.0, 3.0, 0.0, 3.0, 1.0)
    probs = torch.full((1, 1, 3, 3), 0.4)
    occ = torch.zeros(1, 1, 3, 3)
    occ[0, 0, 1, 1] = 1
    point = torch.tensor([[[1.5, 1.5]]])
    one, frame = torch.ones(1, 1, dtype=torch.bool), torch.tensor([0])
    # a detection on the pedestrian: the ring (d <= 0.5) is its own, occupied, cell: not counted
    empty = MissedRingControl(1, grid)
    empty.update(probs, occ, point, one, frame, torch.tensor([[1.5, 1.5]]), frame)
    none = MissedRingControl(1, grid)
    none.update(probs, occ, point[:0], one[:0], frame[:0], torch.zeros(0, 2), frame[:0])
    for out in (empty.compute(), none.compute(), MissedRingControl(1, grid).compute()):
        assert math.isnan(out["mean_prob"].item()) and out["count"].item() == 0
        assert math.isnan(out["mean_prob_final"].item())
    # no detection in the frame: the ring is every unoccupied cell
    free = MissedRingControl(1, grid)
    free.update(probs, occ, point, one, frame, torch.zeros(0, 2), frame[:0])
    assert free.compute()["mean_prob"].item() == pytest.approx(0.4)


def _ring_args():
    g = torch.Generator().manual_seed(9)
    return list(ring_case(g, B=2, T=2, N=6, D=3))


@pytest.mark.parametrize(
    ("i", "bad", "cls"),
    [
        (1, lambda o: o[:, :1], "both"),  # occupancy shape
        (1, lambda o: o * 0.5, "both"),  # occupancy not 0/1
        (0, lambda p: p + 1.0, "both"),  # probabilities above 1
        (2, lambda x: x * math.inf, "both"),  # non-finite valid point
        (4, lambda f: f + 5, "both"),  # frame out of range
        (5, lambda d: d[:, :1], "ring"),  # det_xy shape
        (5, lambda d: d * math.nan, "ring"),  # det_xy NaN
        (6, lambda b: b.float(), "ring"),  # det_batch float
        (6, lambda b: b + 2, "ring"),  # det_batch out of range
    ],
)
def test_value_errors(i: int, bad, cls: str) -> None:
    args = _ring_args()
    args[i] = bad(args[i])
    metrics = [MissedRingControl(2, GRID)]
    if cls == "both":
        metrics.append(MissedOccupancyAP(2, GRID, RADIUS, 100))
    for metric in metrics:
        n = 5 if isinstance(metric, MissedOccupancyAP) else 7
        with pytest.raises(ValueError, match=type(metric).__name__):
            metric.update(*args[:n])
    for kwargs in ({"occupancy_radius": -0.1}, {"occupancy_radius": math.nan}, {"num_bins": 0}):
        with pytest.raises(ValueError, match="MissedOccupancyAP"):
            MissedOccupancyAP(**{"num_steps": 2, "scene_grid": GRID, "occupancy_radius": 0.3,
                                 **kwargs})  # fmt: skip
