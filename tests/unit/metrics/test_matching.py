"""Greedy centre-distance matching: hand-made cases and a brute-force reference."""

from __future__ import annotations

import math
import time

import numpy as np
import torch

from pedpnp.metrics import greedy_match


def _t(x, dtype=torch.float32) -> torch.Tensor:
    return torch.tensor(x, dtype=dtype)


def _match(pxy, ps, pb, gxy, gb, thr=0.5) -> list[int]:
    out = greedy_match(
        _t(pxy).reshape(-1, 2),
        _t(ps),
        _t(pb, torch.long),
        _t(gxy).reshape(-1, 2),
        _t(gb, torch.long),
        thr,
    )
    assert out.dtype == torch.long
    return out.tolist()


def brute_force_match(pxy, ps, pb, gxy, gb, thr) -> list[int]:
    """Plain-Python reference: visit detections by descending score, take the nearest free truth."""
    order = sorted(range(len(ps)), key=lambda i: (-ps[i], i))
    taken: set[int] = set()
    out = [-1] * len(ps)
    for i in order:
        best, best_d = -1, math.inf
        for j in range(len(gb)):
            if j in taken or gb[j] != pb[i]:
                continue
            d = math.hypot(pxy[i][0] - gxy[j][0], pxy[i][1] - gxy[j][1])
            if d < thr and d < best_d:
                best, best_d = j, d
        if best >= 0:
            taken.add(best)
            out[i] = best
    return out


def test_higher_score_wins_contested_truth() -> None:
    # Detection 0 is nearer but has the lower score: detection 1 takes the only truth.
    assert _match([[0.1, 0], [0.3, 0]], [0.2, 0.9], [0, 0], [[0, 0]], [0]) == [-1, 0]
    # With a second truth in reach, the loser falls back to it.
    assert _match([[0.1, 0], [0.3, 0]], [0.2, 0.9], [0, 0], [[0, 0], [0.4, 0]], [0, 0]) == [0, 1]


def test_nearest_free_truth_is_taken() -> None:
    assert _match([[1.0, 0]], [0.5], [0], [[1.4, 0], [1.1, 0], [0.7, 0]], [0, 0, 0]) == [1]


def test_greedy_not_optimal_assignment() -> None:
    # Greedy by score: A (high score) takes g0, its nearest; B can only reach g0 and stays
    # unmatched, although an optimal assignment would match both.
    pxy = [[0.0, 0.0], [-0.4, 0.0]]
    gxy = [[-0.1, 0.0], [0.3, 0.0]]
    assert _match(pxy, [0.9, 0.8], [0, 0], gxy, [0, 0]) == [0, -1]


def test_threshold_is_strict() -> None:
    assert _match([[0.49, 0]], [1.0], [0], [[0, 0]], [0]) == [0]
    assert _match([[0.5, 0]], [1.0], [0], [[0, 0]], [0]) == [-1]
    assert _match([[3.0, 4.0]], [1.0], [0], [[0, 0]], [0], thr=5.0) == [-1]
    assert _match([[3.0, 4.0]], [1.0], [0], [[0, 0]], [0], thr=5.01) == [0]


def test_different_frames_never_match() -> None:
    assert _match([[0, 0], [5, 5]], [0.9, 0.8], [0, 1], [[5, 5], [0, 0]], [0, 1]) == [-1, -1]
    assert _match([[0, 0], [5, 5]], [0.9, 0.8], [0, 1], [[5, 5], [0, 0]], [1, 0]) == [1, 0]


def test_empty_inputs() -> None:
    assert _match(np.zeros((0, 2)), [], [], [[0, 0]], [0]) == []
    assert _match([[0, 0]], [1.0], [0], np.zeros((0, 2)), []) == [-1]


def test_random_against_brute_force() -> None:
    rng = np.random.default_rng(0)
    for trial in range(20):
        G, D, F = rng.integers(0, 40), rng.integers(0, 60), rng.integers(1, 5)
        gxy = rng.uniform(0, 6, (G, 2))
        gb = rng.integers(0, F, G)
        pxy = rng.uniform(0, 6, (D, 2))
        pb = rng.integers(0, F, D)
        ps = rng.random(D).round(1)  # ties in score: input order breaks them
        thr = [0.3, 0.5, 1.0, 2.0][trial % 4]
        got = _match(pxy.tolist(), ps.tolist(), pb.tolist(), gxy.tolist(), gb.tolist(), thr)
        want = brute_force_match(pxy.tolist(), ps.tolist(), pb.tolist(), gxy.tolist(), gb, thr)
        assert got == want, trial
        taken = [j for j in got if j >= 0]
        assert len(taken) == len(set(taken))


def test_fast_enough_for_hundreds() -> None:
    rng = np.random.default_rng(1)
    D, G = 800, 600
    pxy, gxy = torch.tensor(rng.uniform(0, 20, (D, 2))), torch.tensor(rng.uniform(0, 20, (G, 2)))
    pb, gb = torch.tensor(rng.integers(0, 4, D)), torch.tensor(rng.integers(0, 4, G))
    start = time.perf_counter()
    out = greedy_match(pxy, torch.tensor(rng.random(D)), pb, gxy, gb, 2.0)
    assert time.perf_counter() - start < 1.0
    assert (out >= 0).sum() > 0
