"""The k-nearest / radius interaction graph against a brute-force loop."""

import torch

from pedpnp.models.layers import knn_radius_graph


def brute(xy, batch_idx, k, radius):
    edges = set()
    for i in range(len(xy)):
        cands = [
            (torch.dist(xy[i], xy[j]).item(), j)
            for j in range(len(xy))
            if j != i and batch_idx[j] == batch_idx[i]
        ]
        for d, j in sorted(cands)[:k]:
            if d < radius:
                edges.add((j, i))
    return edges


def test_knn_radius_graph_matches_brute_force():
    g = torch.Generator().manual_seed(1)
    xy = torch.rand(40, 2, generator=g) * 60
    batch_idx = torch.randint(0, 3, (40,), generator=g)
    src, dst = knn_radius_graph(xy, batch_idx, k=6, radius=32.0)
    assert set(zip(src.tolist(), dst.tolist(), strict=True)) == brute(xy, batch_idx, 6, 32.0)
    assert (batch_idx[src] == batch_idx[dst]).all()


def test_small_frames():
    src, dst = knn_radius_graph(torch.zeros(1, 2), torch.zeros(1, dtype=torch.long))
    assert src.numel() == 0 and dst.numel() == 0
    src, dst = knn_radius_graph(torch.tensor([[0.0, 0.0], [40.0, 0.0]]), torch.tensor([0, 0]))
    assert src.numel() == 0  # beyond the radius
    src, dst = knn_radius_graph(torch.tensor([[0.0, 0.0], [4.0, 0.0]]), torch.tensor([0, 1]))
    assert src.numel() == 0  # different frames
