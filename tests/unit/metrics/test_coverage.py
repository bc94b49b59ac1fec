"""MissedCoverage against a brute-force loop, hand-built maps, edge cases and input checks."""

from __future__ import annotations

import math

import pytest
import torch

from pedpnp.core.geometry import BEVGrid
from pedpnp.metrics import MissedCoverage

GRID = BEVGrid.centred(4, 6, 1.0)  # x in [-3, 3) -> 6 columns, y in [-2, 2) -> 4 rows
KEYS = ("mean_prob", "mean_prob_final", "recall", "recall_final", "count", "num_missed", "outside")


def brute(probs, points, valid, point_batch, grid, threshold):
    """Plain Python over every (pedestrian, step): the metric's definition written out."""
    _, T, H, W = probs.shape
    psum, hits, counts, outs = [0.0] * T, [0] * T, [0] * T, [0] * T
    missed = 0
    for m in range(points.shape[0]):
        any_counted = False
        for t in range(T):
            if not bool(valid[m, t]):
                continue
            x, y = float(points[m, t, 0]), float(points[m, t, 1])
            if not (grid.x_min <= x < grid.x_max and grid.y_min <= y < grid.y_max):
                outs[t] += 1
                continue
            col = min(math.floor((x - grid.x_min) / grid.resolution), W - 1)
            row = min(math.floor((y - grid.y_min) / grid.resolution), H - 1)
            p = float(probs[int(point_batch[m]), t, row, col])
            psum[t] += p
            hits[t] += p >= threshold
            counts[t] += 1
            any_counted = True
        missed += any_counted
    n = sum(counts)
    per = [s / c if c else math.nan for s, c in zip(psum, counts, strict=True)]
    rec = [h / c if c else math.nan for h, c in zip(hits, counts, strict=True)]
    return {
        "mean_prob": sum(psum) / n if n else math.nan,
        "mean_prob_final": per[-1],
        "mean_prob_per_step": per,
        "recall": sum(hits) / n if n else math.nan,
        "recall_final": rec[-1],
        "recall_per_step": rec,
        "count": n,
        "num_missed": missed,
        "outside": sum(outs),
    }


def assert_matches(out: dict, want: dict, abs_tol: float = 1e-12) -> None:
    assert set(out) == set(want)
    for k, v in want.items():
        got = out[k].tolist()
        assert out[k].dtype == torch.float64, k
        vs, gs = (v, got) if isinstance(v, list) else ([v], [got])
        assert len(vs) == len(gs), k
        for a, b in zip(gs, vs, strict=True):
            if math.isnan(b):
                assert math.isnan(a), (k, a)
            else:
                assert a == pytest.approx(b, abs=abs_tol), (k, a, b)


def random_case(g: torch.Generator, T: int, grid: BEVGrid, B: int, M: int):
    H, W = grid.shape
    # a non-contiguous map (the metric must index it correctly without assuming a layout)
    probs = torch.rand(B, W, H, T, generator=g, dtype=torch.float64).permute(0, 3, 2, 1)
    probs[probs < 0.1] = 0.0
    probs[probs > 0.95] = 1.0
    lo = torch.tensor([grid.x_min - 2.0, grid.y_min - 2.0], dtype=torch.float64)
    span = torch.tensor([grid.x_max - grid.x_min + 4, grid.y_max - grid.y_min + 4]).double()
    points = lo + torch.rand(M, T, 2, generator=g, dtype=torch.float64) * span
    # some points exactly on cell edges and on the grid's own edges
    edge = torch.rand(M, T, generator=g) < 0.15
    snapped = torch.stack(
        [
            grid.x_min + torch.randint(0, W + 1, (M, T), generator=g) * grid.resolution,
            grid.y_min + torch.randint(0, H + 1, (M, T), generator=g) * grid.resolution,
        ],
        -1,
    ).double()
    points = torch.where(edge[..., None], snapped, points)
    valid = torch.rand(M, T, generator=g) < 0.75
    points[~valid] = float("nan")  # invalid steps are never read
    point_batch = torch.randint(0, B, (M,), generator=g)
    return probs, points, valid, point_batch


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_random_against_brute_force(seed: int) -> None:
    g = torch.Generator().manual_seed(seed)
    res = [0.25, 0.5, 1.0][seed % 3]
    H, W = (
        int(torch.randint(3, 12, (1,), generator=g)),
        int(torch.randint(3, 12, (1,), generator=g)),
    )
    x0 = float(torch.randint(-20, 5, (1,), generator=g)) * 0.5
    y0 = float(torch.randint(-20, 5, (1,), generator=g)) * 0.5
    grid = BEVGrid(x0, x0 + W * res, y0, y0 + H * res, res)
    T, threshold = 4, [0.5, 0.3, 0.8, 0.5][seed]
    metric = MissedCoverage(T, grid, threshold=threshold)
    batches = [random_case(g, T, grid, B=3, M=40) for _ in range(3)]
    for b in batches:
        metric.update(*b)
    # brute force over the concatenation (frames are per batch: offset them)
    probs = torch.cat([b[0] for b in batches])
    points = torch.cat([b[1] for b in batches])
    valid = torch.cat([b[2] for b in batches])
    point_batch = torch.cat([b[3] + 3 * k for k, b in enumerate(batches)])
    want = brute(probs, points, valid, point_batch, grid, threshold)
    assert want["count"] > 20 and want["outside"] > 5  # both branches really exercised
    assert 0 < want["recall"] < 1 and 0 < want["num_missed"] < 120
    out = metric.compute()
    assert_matches(out, want)
    assert out["mean_prob_per_step"].shape == (T,) and out["recall_per_step"].shape == (T,)


def test_float32_and_bfloat16_maps() -> None:
    g = torch.Generator().manual_seed(5)
    probs, points, valid, pb = random_case(g, 3, GRID, B=2, M=30)
    for dtype in (torch.float32, torch.bfloat16):
        p = probs.to(dtype)
        metric = MissedCoverage(3, GRID)
        metric.update(p, points.float(), valid, pb.int())
        want = brute(p.double(), points.float().double(), valid, pb, GRID, 0.5)
        assert_matches(metric.compute(), want)


def hand_case():
    """Three missed pedestrians over two frames, two steps, on GRID (x -> column, y -> row)."""
    points = torch.tensor(
        [
            [[2.5, -1.5], [-2.5, 1.5]],  # frame 0: cells (row 0, col 5) then (row 3, col 0)
            [[0.2, 0.7], [1.9, -0.1]],  # frame 1: (2, 3) then (1, 4)
            [[-0.5, 0.0], [9.0, 0.0]],  # frame 0: (2, 2) then off the grid (x >= 3)
        ]
    )
    cells = [(0, 0, 0, 5), (0, 1, 3, 0), (1, 0, 2, 3), (1, 1, 1, 4), (0, 0, 2, 2)]  # (b, t, r, c)
    valid = torch.ones(3, 2, dtype=torch.bool)
    return points, valid, torch.tensor([0, 1, 0]), cells


def test_hand_built_exact_map_and_shifted_map() -> None:
    points, valid, pb, cells = hand_case()
    exact = torch.zeros(2, 2, 4, 6)
    for b, t, r, c in cells:
        exact[b, t, r, c] = 1.0
    metric = MissedCoverage(2, GRID)
    metric.update(exact, points, valid, pb)
    out = metric.compute()
    assert out["mean_prob"].item() == 1.0 and out["recall"].item() == 1.0
    assert out["mean_prob_per_step"].tolist() == [1.0, 1.0]
    assert out["recall_final"].item() == 1.0
    assert out["count"].item() == 5 and out["outside"].item() == 1
    assert out["num_missed"].item() == 3
    # the transposed reading (x -> row) or the wrong frame would miss: one cell over is 0
    for dims in ((2,), (3,)):  # shifted along y (rows), then along x (columns)
        for shift in (1, -1):
            m = MissedCoverage(2, GRID)
            m.update(torch.roll(exact, shift, dims), points, valid, pb)
            o = m.compute()
            assert o["mean_prob"].item() == 0.0 and o["recall"].item() == 0.0, (dims, shift)
            assert o["count"].item() == 5
    swapped = MissedCoverage(2, GRID)
    swapped.update(exact.flip(0), points, valid, pb)  # frames swapped
    assert swapped.compute()["mean_prob"].item() == 0.0


def test_threshold_is_greater_or_equal() -> None:
    points, valid, pb, cells = hand_case()
    for value, thr, want in ((0.5, 0.5, 1.0), (0.25, 0.25, 1.0), (0.5, 0.5000001, 0.0)):
        probs = torch.zeros(2, 2, 4, 6, dtype=torch.float64)
        for b, t, r, c in cells:
            probs[b, t, r, c] = value
        metric = MissedCoverage(2, GRID, threshold=thr)
        metric.update(probs, points, valid, pb)
        out = metric.compute()
        assert out["recall"].item() == want and out["recall_per_step"].tolist() == [want] * 2
        assert out["mean_prob"].item() == pytest.approx(value)
    just_below = torch.zeros(2, 2, 4, 6, dtype=torch.float64)
    just_below[0, 0, 0, 5] = math.nextafter(0.5, 0.0)
    just_below[1, 0, 2, 3] = 0.5
    metric = MissedCoverage(2, GRID)
    metric.update(just_below, points, valid, pb)
    out = metric.compute()
    assert out["recall_per_step"][0].item() == pytest.approx(1 / 3)  # 3 counted at step 0
    assert out["recall_per_step"][1].item() == 0.0
    assert out["recall"].item() == pytest.approx(1 / 5)
    # threshold 0: every counted pair is a hit, even at probability 0
    zero = MissedCoverage(2, GRID, threshold=0.0)
    zero.update(torch.zeros(2, 2, 4, 6), points, valid, pb)
    assert zero.compute()["recall"].item() == 1.0 and zero.compute()["mean_prob"].item() == 0.0


@pytest.mark.filterwarnings("ignore:The ``compute`` method:UserWarning")
def test_nan_when_nothing_counted() -> None:
    empty = MissedCoverage(2, GRID).compute()
    points, valid, pb, _ = hand_case()
    off = MissedCoverage(2, GRID)
    off.update(torch.ones(2, 2, 4, 6), points + torch.tensor([10.0, 0.0]), valid, pb)
    invalid = MissedCoverage(2, GRID)
    invalid.update(torch.ones(2, 2, 4, 6), points, torch.zeros_like(valid), pb)
    none = MissedCoverage(2, GRID)
    none.update(torch.ones(2, 2, 4, 6), points[:0], valid[:0], pb[:0])
    none.update(torch.ones(0, 2, 4, 6), points[:0], valid[:0], pb[:0])
    for out, outside in (
        (empty, 0),
        (off.compute(), 6),
        (invalid.compute(), 0),
        (none.compute(), 0),
    ):
        for k in ("mean_prob", "mean_prob_final", "recall", "recall_final"):
            assert math.isnan(out[k].item()), k
        assert torch.isnan(out["mean_prob_per_step"]).all()
        assert torch.isnan(out["recall_per_step"]).all()
        assert out["count"].item() == 0 and out["num_missed"].item() == 0
        assert out["outside"].item() == outside
        assert all(v.dtype == torch.float64 for v in out.values())
    # a step with nothing counted is NaN while the others are numbers
    part = MissedCoverage(2, GRID)
    only_first = valid.clone()
    only_first[:, 1] = False
    part.update(torch.full((2, 2, 4, 6), 0.25), points, only_first, pb)
    out = part.compute()
    assert out["mean_prob_per_step"][0].item() == 0.25 and math.isnan(out["mean_prob_final"].item())
    assert math.isnan(out["recall_final"].item()) and out["mean_prob"].item() == 0.25


def test_batch_order_invariance() -> None:
    g = torch.Generator().manual_seed(7)
    a = random_case(g, 3, GRID, B=2, M=25)
    b = random_case(g, 3, GRID, B=3, M=20)
    two = MissedCoverage(3, GRID)
    two.update(*a)
    two.update(*b)
    one = MissedCoverage(3, GRID)
    one.update(torch.cat([a[0], b[0]]), torch.cat([a[1], b[1]]), torch.cat([a[2], b[2]]),
               torch.cat([a[3], b[3] + 2]))  # fmt: skip
    rev = MissedCoverage(3, GRID)  # the other update order, pedestrians permuted
    perm = torch.randperm(20, generator=g)
    rev.update(b[0], b[1][perm], b[2][perm], b[3][perm])
    rev.update(*a)
    for m in (one, rev):
        for name in ("hit", "count", "outside", "num_missed"):
            assert torch.equal(getattr(m, name), getattr(two, name)), name
        torch.testing.assert_close(m.prob_sum, two.prob_sum, rtol=0, atol=1e-12)
    assert int(two.count.sum()) > 10


@pytest.mark.filterwarnings("ignore:The ``compute`` method:UserWarning")  # states set by hand
def test_states_sum_reduce_like_ddp() -> None:
    g = torch.Generator().manual_seed(11)
    batches = [random_case(g, 3, GRID, B=2, M=15) for _ in range(4)]
    single, rank0, rank1, merged = (MissedCoverage(3, GRID) for _ in range(4))
    for i, b in enumerate(batches):
        single.update(*b)
        (rank0 if i % 2 else rank1).update(*b)
    fresh = MissedCoverage(3, GRID)
    assert set(fresh._reductions) == {"prob_sum", "hit", "count", "outside", "num_missed"}
    for name, fx in fresh._reductions.items():  # what torchmetrics' sync does with "sum"
        setattr(fresh, name, fx(torch.stack([getattr(rank0, name), getattr(rank1, name)])))
    merged.merge_state(rank0)
    merged.merge_state(rank1)
    want = single.compute()
    assert want["count"].item() > 0
    for got in (fresh.compute(), merged.compute()):
        for k in want:
            torch.testing.assert_close(got[k], want[k], rtol=0, atol=1e-12, equal_nan=True)
    assert fresh.prob_sum.dtype == torch.float64 and fresh.count.dtype == torch.long


def _inputs():
    points, valid, pb, _ = hand_case()
    return torch.zeros(2, 2, 4, 6), points, valid, pb


def _bad(i: int, value):
    args = list(_inputs())
    args[i] = value(args[i]) if callable(value) else value
    return args


BAD = {
    "probs ndim": _bad(0, lambda p: p[0]),
    "probs steps": _bad(0, lambda p: p[:, :1]),
    "probs grid transposed": _bad(0, lambda p: p.transpose(2, 3)),
    "probs above 1": _bad(0, lambda p: p + 1.5),
    "probs negative": _bad(0, lambda p: p - 0.1),
    "probs NaN": _bad(0, lambda p: p * math.nan),
    "points shape": _bad(1, lambda x: x[..., :1]),
    "points steps": _bad(1, lambda x: x[:, :1]),
    "points NaN at a valid step": _bad(1, lambda x: torch.where(x > 2, math.nan, x)),
    "points inf at a valid step": _bad(1, lambda x: x * math.inf),
    "valid shape": _bad(2, lambda v: v[:, :1]),
    "valid not bool": _bad(2, lambda v: v.float()),
    "point_batch shape": _bad(3, lambda b: b[:2]),
    "point_batch float": _bad(3, lambda b: b.float()),
    "point_batch too large": _bad(3, lambda b: b + 1),
    "point_batch negative": _bad(3, lambda b: b - 1),
}


@pytest.mark.parametrize("case", list(BAD))
def test_value_errors(case: str) -> None:
    metric = MissedCoverage(2, GRID)
    with pytest.raises(ValueError, match="MissedCoverage"):
        metric.update(*BAD[case])
    assert int(metric.count.sum()) == 0 and int(metric.outside.sum()) == 0  # nothing added


def test_value_errors_constructor_and_nan_at_invalid_step_is_fine() -> None:
    for kwargs in (
        {"num_steps": 0},
        {"threshold": 1.5},
        {"threshold": -0.1},
        {"threshold": math.nan},
    ):
        with pytest.raises(ValueError, match="MissedCoverage"):
            MissedCoverage(**{"num_steps": 2, "scene_grid": GRID, **kwargs})
    probs, points, valid, pb = _inputs()
    points[0, 1] = math.nan
    valid[0, 1] = False
    metric = MissedCoverage(2, GRID)
    metric.update(probs, points, valid, pb)
    assert metric.compute()["count"].item() == 4 and metric.compute()["mean_prob"].item() == 0.0


def test_cell_of_the_real_coordinates_at_cell_edges() -> None:
    # float64 points a hair below a cell edge stay in the lower cell (float32 would round them up)
    below = 1.0 - 1e-9  # float32(below) == 1.0
    points = torch.tensor(
        [[[below, 0.5]], [[0.5, below]], [[1.0, 0.5]], [[2.5, -2.0]]], dtype=torch.float64
    )
    probs = torch.zeros(1, 1, 4, 6, dtype=torch.float64)
    probs[0, 0, 2, 3] = 1.0  # x in [0, 1), y in [0, 1)
    probs[0, 0, 0, 5] = 0.5  # x in [2, 3), y in [-2, -1): the grid's lower edge is inside
    metric = MissedCoverage(1, GRID)
    metric.update(probs, points, torch.ones(4, 1, dtype=torch.bool), torch.zeros(4).long())
    out = metric.compute()
    assert out["mean_prob"].item() == pytest.approx((1.0 + 1.0 + 0.0 + 0.5) / 4)
    assert out["recall"].item() == 0.75 and out["outside"].item() == 0
