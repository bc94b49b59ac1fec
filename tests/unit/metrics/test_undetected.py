"""UndetectedOccupancy against a brute-force loop and hand values."""

from __future__ import annotations

import math

import pytest
import torch

from pedpnp.core.geometry import BEVGrid
from pedpnp.metrics import UndetectedOccupancy

GRID = BEVGrid.centred(4, 6, 1.0)  # x in [-3, 3), y in [-2, 2)


def test_hand_value_rotation_and_aggregation() -> None:
    # Actor 0 at (10, 0) facing +y (heading pi/2): the ego point (10, 2) is actor-frame (2, 0).
    pmf = torch.zeros(2, 1, 4, 6, dtype=torch.float64)
    pmf[0, 0, 2, 5] = 0.4  # actor frame cell x in [2, 3), y in [0, 1)
    pmf[1, 0, 2, 5] = 0.5  # actor 1 at the origin facing +x: the same cell is ego (2..3, 0..1)
    poses = torch.tensor([[10.0, 0.0, math.pi / 2], [0.0, 0.0, 0.0]])
    metric = UndetectedOccupancy(1, GRID)
    # Missed pedestrian at ego (10 - 0.5, 2.5) -> actor-0 frame (2.5, 0.5): p = 0.4 from actor 0.
    # A second one at ego (2.5, 0.5): actor 1 gives 0.5; actor 0 puts it off its grid.
    fut = torch.tensor([[[9.5, 2.5]], [[2.5, 0.5]]])
    metric.update(pmf, poses, torch.tensor([0, 0]), fut, torch.ones(2, 1, dtype=torch.bool),
                  torch.tensor([0, 0]))  # fmt: skip
    assert metric.compute()["value"].item() == pytest.approx((0.4 + 0.5) / 2)
    # The same pedestrian seen by two actors: 1 - (1 - 0.4)(1 - 0.5), not the sum.
    pmf2 = pmf.clone()
    poses2 = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    m2 = UndetectedOccupancy(1, GRID)
    m2.update(pmf2, poses2, torch.tensor([0, 0]), fut[1:], torch.ones(1, 1, dtype=torch.bool),
              torch.tensor([0]))  # fmt: skip
    assert m2.compute()["value"].item() == pytest.approx(1 - 0.6 * 0.5)
    # Actors of another frame never count.
    m3 = UndetectedOccupancy(1, GRID)
    m3.update(pmf2, poses2, torch.tensor([1, 1]), fut[1:], torch.ones(1, 1, dtype=torch.bool),
              torch.tensor([0]))  # fmt: skip
    assert m3.compute()["value"].item() == 0.0


def brute(pmf, poses, bidx, fut, valid, mb):
    T = pmf.shape[1]
    sums, counts = [0.0] * T, [0] * T
    for m in range(fut.shape[0]):
        for t in range(T):
            if not valid[m, t]:
                continue
            miss = 1.0
            for d in range(pmf.shape[0]):
                if bidx[d] != mb[m]:
                    continue
                x, y, h = poses[d].tolist()
                dx, dy = fut[m, t, 0].item() - x, fut[m, t, 1].item() - y
                lx, ly = math.cos(h) * dx + math.sin(h) * dy, -math.sin(h) * dx + math.cos(h) * dy
                if GRID.x_min <= lx < GRID.x_max and GRID.y_min <= ly < GRID.y_max:
                    c = int((lx - GRID.x_min) // GRID.resolution)
                    r = int((ly - GRID.y_min) // GRID.resolution)
                    miss *= 1 - pmf[d, t, r, c].item()
            sums[t] += 1 - miss
            counts[t] += 1
    return sum(sums) / sum(counts), [
        s / c if c else math.nan for s, c in zip(sums, counts, strict=True)
    ]


def test_random_against_brute_force_and_empty() -> None:
    g = torch.Generator().manual_seed(0)
    metric = UndetectedOccupancy(3, GRID)
    all_inputs = []
    for _ in range(3):
        D, M = 5, 4
        pmf = torch.softmax(torch.randn(D, 3, 24, generator=g, dtype=torch.float64), -1)
        pmf = pmf.reshape(D, 3, 4, 6)
        poses = torch.cat([torch.rand(D, 2, generator=g) * 4, torch.rand(D, 1, generator=g) * 6], 1)
        bidx = torch.randint(0, 2, (D,), generator=g)
        fut = torch.rand(M, 3, 2, generator=g) * 6 - 1
        valid = torch.rand(M, 3, generator=g) < 0.8
        mb = torch.randint(0, 2, (M,), generator=g)
        fut[~valid] = float("nan")  # invalid steps are never read
        metric.update(pmf, poses.double(), bidx, fut.double(), valid, mb)
        all_inputs.append((pmf, poses.double(), bidx, fut.double(), valid, mb))
    # brute force over the concatenation (frames are per batch: offset them)
    cat = [torch.cat([b[i] + (2 * k if i in (2, 5) else 0) for k, b in enumerate(all_inputs)])
           for i in range(6)]  # fmt: skip
    want, want_steps = brute(*cat)
    out = metric.compute()
    assert out["value"].item() == pytest.approx(want, abs=1e-9)
    assert out["value"].item() > 0
    for t in range(3):
        assert out["per_step"][t].item() == pytest.approx(want_steps[t], abs=1e-9)
    empty = UndetectedOccupancy(3, GRID)
    empty.update(pmf[:0], poses[:0], bidx[:0], fut[:0], valid[:0], mb[:0])
    assert math.isnan(empty.compute()["value"].item()) and empty.compute()["count"] == 0
    with pytest.raises(ValueError):
        empty.update(pmf * float("nan"), poses, bidx, fut[:0], valid[:0], mb[:0])
