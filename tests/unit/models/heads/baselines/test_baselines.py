"""The five baselines: shapes, empty frames, one actor, permutation equivariance, overfitting,
and each head's own mechanism (anchors, variety loss, kernel adjacency, relative poses)."""

import math

import pytest
import torch
from tests.helpers import factories
from tests.helpers.factories import make_batch, make_module

from pedpnp.core.geometry import BEVGrid
from pedpnp.models.heads.baselines import (
    AnchorBank,
    DRFNetHead,
    MultiPathHead,
    SocialSTGCNNHead,
    SpAGNNHead,
    STGATHead,
    kmeans,
)
from pedpnp.models.heads.baselines.common import relative_pose
from pedpnp.models.heads.baselines.social_stgcnn import kernel_adjacency

SCENE = BEVGrid(-8.0, 8.0, -8.0, 8.0, 1.0)
ACTOR = BEVGrid.centred(8, 8, 0.5)
T, C = 3, 6
SMALL = dict(
    state_channels=8,
    emb_channels=4,
    message_channels=16,
    scene_channels=8,
    rounds=1,
    actor_layers=1,
)
HEADS = {
    "spagnn": (SpAGNNHead, {}),
    "multipath": (MultiPathHead, {"num_anchors": 4, "anchor_batches": 1}),
    "drfnet": (DRFNetHead, {}),
    "stgat": (STGATHead, {"train_samples": 6, "eval_samples": 10}),
    "social_stgcnn": (SocialSTGCNNHead, {}),
}


def make_head(name: str, seed: int = 0, **kw):
    torch.manual_seed(seed)
    cls, extra = HEADS[name]
    return cls(C, SCENE, ACTOR, T, **SMALL, **{**extra, **kw})


def scene_batch(n_per_frame=(3, 2), seed=0):
    g = torch.Generator().manual_seed(seed)
    b, n = len(n_per_frame), sum(n_per_frame)
    context = torch.randn(b, C, *SCENE.shape, generator=g)
    boxes = torch.zeros(n, 5)
    boxes[:, :2] = torch.rand(n, 2, generator=g) * 8 - 4
    boxes[:, 2] = torch.rand(n, generator=g) * 6 - 3
    boxes[:, 3:] = 0.6
    batch_idx = torch.repeat_interleave(
        torch.arange(b), torch.tensor(n_per_frame, dtype=torch.long)
    )
    heading = torch.stack([torch.cos(boxes[:, 2]), torch.sin(boxes[:, 2])], -1)
    steps = torch.arange(1, T + 1).float()[None, :, None]
    future = boxes[:, None, :2] + 0.6 * steps * heading[:, None]
    return context, boxes, batch_idx, future


@pytest.mark.parametrize("name", HEADS)
@pytest.mark.parametrize("train", [True, False])
def test_shapes_and_probabilities(name, train):
    head = make_head(name).train(train)
    context, boxes, batch_idx, future = scene_batch()
    out = head(context, boxes, batch_idx)
    pmf = out.motion.pmf()
    assert pmf.shape == (5, T, *ACTOR.shape)
    assert (pmf >= 0).all() and (pmf.flatten(2).sum(-1) <= 1 + 1e-5).all()
    assert out.scene.shape == (2, T, *SCENE.shape)
    assert (out.scene >= 0).all() and (out.scene <= 1).all()
    loss, applies = out.motion.loss_world(future, boxes[:, :3])
    assert loss.shape == applies.shape == (5, T) and torch.isfinite(loss).all()
    nll, inside = out.motion.nll_world(future, boxes[:, :3])
    assert nll.shape == inside.shape == (5, T) and torch.isfinite(nll).all()


@pytest.mark.parametrize("name", HEADS)
def test_training_loss_backpropagates_to_the_context(name):
    head = make_head(name).train()
    context, boxes, batch_idx, future = scene_batch()
    context.requires_grad_(True)
    loss, applies = head(context, boxes, batch_idx).motion.loss_world(future, boxes[:, :3])
    (loss * applies).sum().backward()
    assert context.grad.abs().sum() > 0


@pytest.mark.parametrize("name", HEADS)
@pytest.mark.parametrize("counts", [(0, 0), (1,), (0, 1)])
def test_empty_frames_and_one_actor(name, counts):
    context, boxes, batch_idx, future = scene_batch(counts)
    for train in (True, False):
        head = make_head(name).train(train)
        out = head(context, boxes, batch_idx)
        n = sum(counts)
        assert out.motion.pmf().shape == (n, T, *ACTOR.shape)
        assert out.scene.shape == (len(counts), T, *SCENE.shape)
        loss, _ = out.motion.loss_world(future, boxes[:, :3])
        assert loss.shape == (n, T) and torch.isfinite(loss).all()
        if n == 0:
            assert out.scene.abs().sum() == 0


@pytest.mark.parametrize("name", HEADS)
def test_permuting_actors_permutes_the_forecasts(name):
    kw = {"noise_dim": 0} if name == "stgat" else {}  # without noise STGAT is deterministic
    head = make_head(name, **kw).eval()
    context, boxes, batch_idx, _ = scene_batch((4, 3))
    perm = torch.randperm(7, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        a = head(context, boxes, batch_idx)
        b = head(context, boxes[perm], batch_idx[perm])
    assert torch.allclose(a.motion.pmf()[perm], b.motion.pmf(), atol=1e-5)
    assert torch.allclose(a.scene, b.scene, atol=1e-5)


@pytest.mark.parametrize("name", HEADS)
def test_overfits_one_fixed_batch(name):
    """The head's own loss on fixed context: NLLs fall by >= log 10 nats (likelihood x10), the
    variety loss (a squared error) by a factor of 10."""
    head = make_head(name).train()
    context, boxes, batch_idx, future = scene_batch()
    opt = torch.optim.Adam(head.parameters(), lr=1e-2)
    losses = []
    for _ in range(50):
        opt.zero_grad()
        loss, applies = head(context, boxes, batch_idx).motion.loss_world(future, boxes[:, :3])
        loss = (loss * applies).sum() / applies.sum()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    first, last = losses[0], min(losses[-5:])
    if name == "stgat":
        assert last < first / 10, (first, last)
    else:
        assert last < first - math.log(10), (first, last)


# -- head-specific mechanisms ----------------------------------------------------------------
def test_kmeans_recovers_separated_clusters():
    g = torch.Generator().manual_seed(0)
    centres = torch.tensor([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]])
    pts = centres.repeat_interleave(50, 0) + 0.1 * torch.randn(150, 2, generator=g)
    got = kmeans(pts, 3, seed=0)
    assert torch.cdist(got, centres).min(0).values.max() < 0.1
    assert torch.equal(got, kmeans(pts, 3, seed=0))  # deterministic


def test_anchor_bank_fits_from_the_first_batches_then_freezes_and_checkpoints():
    bank = AnchorBank(num_anchors=2, num_steps=2, anchor_batches=2)
    assert bank.anchors.abs().sum() == 0  # stationary before any training batch
    fast = torch.tensor([[[1.0, 0.0], [2.0, 0.0]]]).repeat(5, 1, 1)
    still = torch.zeros(5, 2, 2)
    bank.observe(torch.cat([fast, still]), torch.ones(10, dtype=torch.bool))
    assert not bank.frozen
    bank.observe(torch.cat([fast, still]), torch.ones(10, dtype=torch.bool))
    assert bank.frozen
    got = bank.anchors.flatten(1)
    want = torch.stack([fast[0].flatten(), still[0].flatten()])
    assert torch.cdist(got, want).min(0).values.max() < 1e-6
    before = bank.anchors.clone()
    bank.observe(torch.full((4, 2, 2), 7.0), torch.ones(4, dtype=torch.bool))
    assert torch.equal(bank.anchors, before)
    again = AnchorBank(2, 2, anchor_batches=2)
    again.load_state_dict(bank.state_dict())
    assert again.frozen and torch.equal(again.anchors, before)


def test_multipath_loss_classifies_the_closest_anchor():
    head = make_head("multipath", anchor_batches=0).train()  # frozen at the zero anchors
    k = head.num_anchors
    head.bank.anchors.copy_(torch.arange(k, dtype=torch.float32)[:, None, None].expand(k, T, 2))
    context, boxes, batch_idx, _ = scene_batch((1,))
    motion = head(context, boxes, batch_idx).motion
    target_local = torch.full((1, T, 2), 2.1)  # anchor 2 is closest
    c, s = math.cos(boxes[0, 2]), math.sin(boxes[0, 2])
    rot = torch.tensor([[c, -s], [s, c]])
    future = boxes[:, None, :2] + target_local @ rot.T
    loss, _ = motion.loss_world(future, boxes[:, :3])
    ce = torch.nn.functional.cross_entropy(motion.logits, torch.tensor([2]))
    nll = motion.component_nll(target_local)[0, 2]
    assert torch.allclose(loss[0], nll + ce / T, atol=1e-4)


def test_stgat_draws_train_and_eval_sample_counts_and_uses_the_best_sample():
    head = make_head("stgat")
    context, boxes, batch_idx, _ = scene_batch((2,))
    assert head.train()(context, boxes, batch_idx).motion.samples.shape == (2, 6, T, 2)
    motion = head.eval()(context, boxes, batch_idx).motion
    assert motion.samples.shape == (2, 10, T, 2)
    with torch.no_grad():
        motion.samples[0, 3] = torch.zeros(T, 2)
    local = torch.zeros(2, T, 2)  # actor 0's truth is sample 3 exactly
    loss, _ = motion.loss_world(boxes[:, None, :2] + local, boxes[:, :3])
    assert loss[0].abs().max() < 1e-10


def test_kernel_adjacency_is_normalised_inverse_distance_within_frames():
    xy = torch.tensor([[0.0, 0.0], [3.0, 4.0], [1.0, 0.0], [0.0, 2.0]])
    frames = torch.tensor([0, 0, 0, 1])
    adj = kernel_adjacency(xy, frames)
    a = torch.zeros(4, 4)
    for i in range(4):
        for j in range(4):
            if frames[i] == frames[j]:
                a[i, j] = 1.0 if i == j else 1.0 / torch.dist(xy[i], xy[j])
    d = a.sum(1).rsqrt()
    assert torch.allclose(adj, d[:, None] * a * d[None, :], atol=1e-6)
    assert adj[3, :3].abs().sum() == 0 and torch.allclose(adj, adj.T)


def test_relative_pose_is_in_the_receivers_frame():
    dst = torch.tensor([[1.0, 1.0, math.pi / 2]])  # receiver faces +y
    src = torch.tensor([[1.0, 3.0, math.pi]])  # 2 m ahead of it, facing -x
    rel = relative_pose(src, dst)
    assert torch.allclose(rel, torch.tensor([[2.0, 0.0, 0.0, 1.0]]), atol=1e-6)


# -- through the LightningModule -------------------------------------------------------------
@pytest.mark.parametrize("name", HEADS)
def test_module_trains_and_evaluates_each_baseline(name):
    """One training step and one validation step of the full module on the hand-made batch."""
    module = make_module()
    cls, extra = HEADS[name]
    module.net.head = cls(
        module.net.backbone.out_channels,
        module.scene_grid,
        factories.ACTOR,
        factories.T,
        **SMALL,
        **extra,
    )
    batch = make_batch()
    loss = module.training_step(batch, 0)
    assert torch.isfinite(loss)
    loss.backward()
    module.eval()
    with torch.no_grad():
        module.validation_step(batch, 0)
