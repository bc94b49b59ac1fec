"""The benchmarks' counting: component labels partition the FLOPs, the split F_actor is counted
as it runs, and the saved-for-backward bytes are attributed."""

from __future__ import annotations

import sys

import pytest
import torch
from hydra import compose, initialize_config_dir
from tests.helpers.paths import CONF, ROOT

sys.path.insert(0, str(ROOT / "benchmarks"))
import _instrument as ins

from pedpnp.training.factory import build


def _step(module, frame) -> None:
    lidar, raster, boxes, batch_idx, target = frame
    context = module.net.backbone(lidar, raster)
    out = module.net.head(context, boxes, batch_idx)
    nll, _ = out.motion.nll_world(target, boxes[:, :3])
    (nll.mean() + out.scene.mean()).backward()


def _sagnn(fine: bool):
    with initialize_config_dir(version_base="1.3", config_dir=str(CONF)):
        cfg = compose("config", overrides=["scale=smoke", "model=sagnn"])
    torch.manual_seed(0)
    _, module = build(cfg)
    ins.label_components(module)
    counter = ins.FlopCounter(module)
    if fine:
        ins.label_sagnn(module.net.head)
    return module, counter


@pytest.mark.parametrize("shared", [True, False])
def test_fine_labels_partition_the_coarse_flops(shared: bool) -> None:
    totals = {}
    for fine in (False, True):
        module, counter = _sagnn(fine)
        module.net.head.shared_receiver = shared
        frame = ins.random_frame(module, 7, "cpu")
        counter.enabled = True
        _step(module, frame)
        totals[fine] = (sum(counter.fwd.values()), sum(counter.bwd.values()), dict(counter.fwd))
    assert totals[True][:2] == totals[False][:2]  # same FLOPs, only relabelled
    fine = totals[True][2]
    for name in ("F_emb", "F_actor", "U_actor", "F_scene", "O_actor", "backbone"):
        assert fine.get(name, 0) > 0, name
    assert fine.get("graph", 0) == 0  # every conv of the message passing has its own label


def test_split_counts_the_receiver_half_once_per_node() -> None:
    module, counter = _sagnn(True)
    head = module.net.head
    frame = ins.random_frame(module, 7, "cpu")
    counts = {}
    for shared in (False, True):
        head.shared_receiver = shared
        counter.reset()
        counter.enabled = True
        _step(module, frame)
        counts[shared] = counter.fwd["F_actor"]
    from pedpnp.models.layers import knn_radius_graph

    src, _ = knn_radius_graph(frame[2][:, :2], frame[3], head.neighbours, head.radius)
    n, e = frame[2].shape[0], src.numel()
    conv = head.f_actor.net[0]
    s = head.actor_grid.height
    side = (s + 2 * conv.padding[0] - conv.kernel_size[0]) // conv.stride[0] + 1
    half = 2 * (conv.in_channels // 2) * conv.out_channels * conv.kernel_size[0] ** 2 * side**2
    # concat: both halves per edge; split: the receiver half per node, the sender half per edge
    assert counts[False] - counts[True] == half * (e - n)


def test_saved_bytes_are_attributed_to_components() -> None:
    module, _ = _sagnn(True)
    saved = ins.SavedBytes()
    frame = ins.random_frame(module, 7, "cpu")
    with saved.recording():
        lidar, raster, boxes, batch_idx, _ = frame
        out = module.net.head(module.net.backbone(lidar, raster), boxes, batch_idx)
    assert saved.bytes["backbone"] > 0 and saved.bytes["U_actor"] > 0
    total = sum(saved.bytes.values())
    with saved.recording():
        out2 = module.net.head(module.net.backbone(lidar, raster), boxes, batch_idx)
    assert sum(saved.bytes.values()) == total  # deterministic, cleared between recordings
    del out, out2
