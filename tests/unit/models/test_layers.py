"""Reusable layers: shapes of the conv, recurrent and grid <-> vector layers, CoordConv values,
and the k-nearest / radius interaction graph against a brute-force loop."""

import pytest
import torch

from pedpnp.core.geometry import BEVGrid
from pedpnp.models.layers import (
    ConvGRU,
    ResidualBlock,
    VectorDecoder,
    VectorEncoder,
    conv_gn_relu,
    coord_channels,
    group_norm,
    knn_radius_graph,
    mlp,
)


def test_group_norm_picks_a_dividing_group_count():
    assert group_norm(64).num_groups == 32
    assert group_norm(24).num_groups == 8
    assert group_norm(6).num_groups == 2


@pytest.mark.parametrize(("layers", "stride", "c_in"), [(1, 1, 8), (2, 2, 4), (3, 1, 4)])
def test_conv_and_residual_block_shapes(layers, stride, c_in):
    x = torch.randn(2, c_in, 16, 16)
    assert conv_gn_relu(c_in, 8, stride).eval()(x).shape == (2, 8, 16 // stride, 16 // stride)
    out = ResidualBlock(c_in, 8, layers, stride)(x)
    assert out.shape == (2, 8, 16 // stride, 16 // stride) and (out >= 0).all()
    with pytest.raises(ValueError, match="layers"):
        ResidualBlock(c_in, 8, 0, stride)


def test_conv_gru_shapes_and_gates():
    gru = ConvGRU(3, 5)
    x, h = torch.randn(4, 3, 8, 8), torch.randn(4, 5, 8, 8)
    out = gru(x, h)
    assert out.shape == (4, 5, 8, 8)
    # update gate saturated at 0: the state passes through unchanged
    torch.nn.init.zeros_(gru.gates.weight)
    torch.nn.init.constant_(gru.gates.bias, -1e4)
    torch.testing.assert_close(gru(x, h), h)


@pytest.mark.parametrize("size", [8, 16, 32, 64])
def test_vector_message_shapes_follow_the_paper(size):
    enc, dec = VectorEncoder(6, 10, size), VectorDecoder(10, 5, size)
    v = enc(torch.randn(3, 6, size, size))
    assert v.shape == (3, 10)
    assert dec(v).shape == (3, 5, size, size)
    if size == 64:  # the paper's kernels/strides/paddings reduce 64 x 64 exactly to 1 x 1
        assert [(m.kernel_size[0], m.stride[0], m.padding[0]) for m in enc.net[::2][:3]] == [
            (8, 4, 2),
            (8, 4, 0),
            (3, 1, 0),
        ]


def test_mlp_shapes():
    net = mlp(4, 16, 3, layers=3)
    assert sum(isinstance(m, torch.nn.Linear) for m in net) == 3
    assert net(torch.randn(7, 4)).shape == (7, 3)
    assert len(mlp(4, 16, 3, layers=1)) == 1


def test_coord_channels_span_minus_one_to_one():
    grid = BEVGrid.centred(8, 8, 0.5)
    cc = coord_channels(grid, 3, torch.device("cpu"))
    assert cc.shape == (3, 2, 8, 8)
    xy = grid.cell_centres(torch.device("cpu"))  # (h, w, 2)
    torch.testing.assert_close(cc[0, 0], xy[..., 0] / 2.0)  # x in [-2, 2] m -> [-1, 1]
    torch.testing.assert_close(cc[0, 1], xy[..., 1] / 2.0)
    assert cc.abs().max() < 1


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
