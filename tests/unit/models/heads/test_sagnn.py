"""SA-GNN: warps put features where the world says, symmetries hold, each ablation switch cuts its path."""

import math

import numpy as np
import pytest
import torch

from pedpnp.core.geometry import BEVGrid, actor_to_actor, actor_to_scene, rotated_roi_align
from pedpnp.models.heads.sagnn import SAGNNHead

SCENE = BEVGrid(-16.0, 16.0, -16.0, 16.0, 1.0)
ACTOR = BEVGrid.centred(16, 16, 0.5)
LADDER = {
    "fcn": dict(coordconv=False, actor_actor=False, actor_scene=False, scene_actor=False),
    "fcn_coordconv": dict(coordconv=True, actor_actor=False, actor_scene=False, scene_actor=False),
    "sagnn_no_scene": dict(coordconv=True, actor_actor=True, actor_scene=False, scene_actor=False),
    "sagnn_no_s2a": dict(coordconv=True, actor_actor=True, actor_scene=True, scene_actor=False),
    "sagnn": dict(coordconv=True, actor_actor=True, actor_scene=True, scene_actor=True),
}


def head(name: str, seed: int = 0, **kw) -> SAGNNHead:
    torch.manual_seed(seed)
    args = dict(state_channels=8, emb_channels=4, message_channels=16, scene_channels=8, rounds=2)
    args.update(kw)
    return SAGNNHead(6, SCENE, ACTOR, 3, **args, **LADDER[name]).eval()


def test_actor_to_actor_warp_moves_a_blob_to_its_world_position():
    """A blob 2 m ahead of sender j appears in receiver i's grid at j's pose + 2 m ahead of j."""
    src = torch.tensor([[1.0, 0.5, math.pi / 2]])  # j faces +y
    dst = torch.tensor([[-1.0, 0.0, 0.0]])  # i faces +x
    maps = torch.zeros(1, 1, *ACTOR.shape)
    r, c = ACTOR.pixel_index(np.array([2.25, 0.25]))
    maps[0, 0, r - 1 : r + 2, c - 1 : c + 2] = 1.0  # blob centred at j-frame (2.25, 0.25)
    out = actor_to_actor(maps, src, dst, ACTOR)
    # world: j + R(90) (2.25, 0.25) = (1 - 0.25, 0.5 + 2.25) -> i-frame: (+1.75, 2.75)
    want = ACTOR.pixel_index(np.array([1.75 + 0.01, 2.75 + 0.01]))
    got = np.unravel_index(out[0, 0].argmax().item(), ACTOR.shape)
    assert abs(got[0] - want[0]) <= 1 and abs(got[1] - want[1]) <= 1
    assert out[0, 0, want[0], want[1]] > 0.5


def test_actor_scene_round_trip_returns_the_blob():
    """actor -> scene -> actor (RoIAlign) puts a blob back in the same actor cell."""
    pose = torch.tensor([[3.0, -2.0, 0.7]])
    maps = torch.zeros(1, 1, *ACTOR.shape)
    maps[0, 0, 9:12, 3:6] = 1.0
    scene = actor_to_scene(maps, ACTOR, pose, SCENE.scaled(1))
    back = rotated_roi_align(scene, SCENE, pose, torch.tensor([0]), ACTOR)
    assert back[0, 0].argmax() == maps[0, 0].flatten().argmax() or back[0, 0, 10, 4] > 0.5
    assert back[0, 0, 10, 4] > 0.5 and back[0, 0, 2, 13] < 0.05


def scene_setup(num: int = 4, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    context = torch.randn(2, 6, *SCENE.shape, generator=g)
    boxes = torch.zeros(num, 5)
    boxes[:, :2] = torch.rand(num, 2, generator=g) * 12 - 6
    boxes[:, 2] = torch.rand(num, generator=g) * 6 - 3
    return context, boxes, torch.tensor([0, 0, 0, 1][:num])


@pytest.mark.parametrize("name", list(LADDER))
def test_permuting_actors_permutes_outputs(name):
    model = head(name)
    context, boxes, batch_idx = scene_setup()
    perm = torch.tensor([2, 0, 3, 1])
    with torch.no_grad():
        a = model(context, boxes, batch_idx)
        b = model(context, boxes[perm], batch_idx[perm])
    assert torch.allclose(a.motion.logits[perm], b.motion.logits, atol=1e-5)
    assert torch.allclose(a.scene, b.scene, atol=1e-5)


def _rot90_scene(context: torch.Tensor, boxes: torch.Tensor):
    """Rotate the world by +90 degrees about the origin: exact on a grid centred at the origin."""
    # (x, y) -> (-y, x): new[row, col] = old[H - 1 - col, row], torch.rot90 with k=-1.
    rotated = torch.rot90(context, k=-1, dims=(2, 3))
    b = boxes.clone()
    b[:, 0], b[:, 1] = -boxes[:, 1], boxes[:, 0]
    b[:, 2] = boxes[:, 2] + math.pi / 2
    return rotated, b


@pytest.mark.parametrize("name", ["fcn_coordconv", "sagnn_no_scene"])
def test_actor_frame_predictions_are_invariant_to_rotating_the_world(name):
    model = head(name)
    context, boxes, batch_idx = scene_setup()
    rot_ctx, rot_boxes = _rot90_scene(context, boxes)
    # sanity of the rotation helper: a cell's feature sits at the rotated world point
    xy = torch.tensor([3.5, -5.5])
    r, c = SCENE.pixel_index(xy.numpy())
    r2, c2 = SCENE.pixel_index(np.array([5.5, 3.5]))
    assert torch.equal(context[0, :, r, c], rot_ctx[0, :, r2, c2])
    with torch.no_grad():
        a = model(context, boxes, batch_idx).motion.logits
        b = model(rot_ctx, rot_boxes, batch_idx).motion.logits
    assert torch.allclose(a, b, atol=1e-3), (a - b).abs().max()


@pytest.mark.parametrize(("name", "tol"), [("sagnn_no_scene", 1e-5), ("sagnn", 5e-3)])
def test_model_is_equivariant_to_translating_the_world_by_whole_cells(name, tol):
    """Convolutions on the scene node are translation- (not rotation-) equivariant. P_agg is exactly
    so; the scene node's GroupNorm pools statistics over the whole canvas, so the zero-padded border
    moving relative to the content shifts them slightly (about 1e-3) for the full model."""
    model = head(name)
    context, boxes, batch_idx = scene_setup()
    context[..., :3, :] = 0  # keep the shifted-in border identical (zeros) on both sides
    context[..., -3:, :] = 0
    context[..., :, :3] = 0
    context[..., :, -3:] = 0
    shifted = torch.roll(context, shifts=(2, 1), dims=(2, 3))  # +2 rows (y), +1 col (x)
    moved = boxes.clone()
    moved[:, 0] += 1.0
    moved[:, 1] += 2.0
    with torch.no_grad():
        a = model(context, boxes, batch_idx)
        b = model(shifted, moved, batch_idx)
    assert torch.allclose(a.motion.logits, b.motion.logits, atol=1e-3)
    assert torch.allclose(a.scene[:, :, 4:-4, 4:-4], b.scene[:, :, 6:-2, 5:-3], atol=tol)


def _perturb_scene_node(model: SAGNNHead):
    def hook(_module, _inp, out):
        return out + 5.0 * torch.randn_like(out)

    return model.scene_init.register_forward_hook(hook)


def test_scene_node_reaches_actors_only_with_scene_to_actor_messages():
    context, boxes, batch_idx = scene_setup()
    for name, should_change in (("sagnn", True), ("sagnn_no_s2a", False)):
        model = head(name)
        with torch.no_grad():
            before = model(context, boxes, batch_idx).motion.logits
            handle = _perturb_scene_node(model)
            after = model(context, boxes, batch_idx).motion.logits
            handle.remove()
        changed = not torch.allclose(before, after, atol=1e-6)
        assert changed == should_change, name


def test_neighbours_reach_an_actor_only_with_actor_to_actor_messages():
    """Perturb actor 1's node state; actor 0 (whose grid overlaps it) hears it only via messages."""
    context = torch.randn(1, 6, *SCENE.shape, generator=torch.Generator().manual_seed(3))
    boxes = torch.tensor([[-1.0, 0.0, 0.0, 0.6, 0.6], [1.5, 0.5, 1.0, 0.6, 0.6]])
    batch_idx = torch.tensor([0, 0])

    def hook(_module, _inp, out):
        out = out.clone()
        out[1] += 3.0 * torch.randn_like(out[1])
        return out

    for name, should_change in (("sagnn_no_scene", True), ("fcn_coordconv", False)):
        model = head(name)
        with torch.no_grad():
            a = model(context, boxes, batch_idx).motion.logits
            handle = model.actor_init.register_forward_hook(hook)
            b = model(context, boxes, batch_idx).motion.logits
            handle.remove()
        assert not torch.allclose(a[1], b[1], atol=1e-6)  # the perturbation is real
        assert (not torch.allclose(a[0], b[0], atol=1e-6)) == should_change, name


@pytest.mark.parametrize("name", list(LADDER))
def test_frames_with_zero_or_one_actor_and_gradients(name):
    model = head(name).train()
    context = torch.randn(2, 6, *SCENE.shape, requires_grad=True)
    out = model(context, torch.tensor([[1.0, 2.0, 0.3, 0.6, 0.6]]), torch.tensor([1]))
    assert out.motion.logits.shape == (1, 3, 16, 16)
    assert out.scene.shape == (2, 3, *SCENE.shape)
    (out.motion.log_pmf()[0, :, 8, 8].sum() + out.scene.sum()).backward()
    assert context.grad[1].abs().sum() > 0  # through RoIAlign
    empty = model(context, torch.zeros(0, 5), torch.zeros(0, dtype=torch.long))
    assert empty.motion.logits.shape == (0, 3, 16, 16)
    assert torch.isfinite(empty.scene).all()


def test_scene_to_actor_needs_the_scene_node():
    with pytest.raises(ValueError, match="scene node"):
        SAGNNHead(6, SCENE, ACTOR, 3, actor_scene=False, scene_actor=True)


@pytest.mark.parametrize("name", ["sagnn", "sagnn_no_s2a"])
def test_untrained_scene_node_outputs_p_agg(name):
    """The residual's last layer starts at zero: scene = P_agg clamped to [floor, 1 - floor]."""
    net = head(name, scene_floor=1e-4)
    torch.manual_seed(1)
    context = torch.randn(2, 6, *SCENE.shape)
    boxes = torch.tensor(
        [[0.0, 0.0, 0.3, 0.6, 0.6], [4.0, -3.0, 2.0, 0.6, 0.6], [1, 1, 0, 0.6, 0.6]]
    )
    out = net(context, boxes, torch.tensor([0, 0, 1]))
    assert out.p_agg.amax() > 1e-3  # the check below is not on an all-floor map
    torch.testing.assert_close(out.scene, out.p_agg.clamp(1e-4, 1 - 1e-4), rtol=1e-5, atol=1e-7)
    # and training moves it: the residual's last layer gets a gradient
    out.scene.sum().backward()
    assert net.o_scene[-1].weight.grad.abs().sum() > 0


def test_frame_without_actors_gets_the_same_scene_alone_or_batched():
    """The scene rounds run on an empty canvas whether or not other frames have actors."""
    net = head("sagnn")
    with torch.no_grad():  # a non-zero residual, so the scene state reaches the output
        net.o_scene[-1].weight.normal_(0.0, 0.5)
    torch.manual_seed(2)
    context = torch.randn(2, 6, *SCENE.shape)
    boxes = torch.tensor([[2.0, 1.0, 0.0, 0.6, 0.6]])
    with torch.no_grad():
        batched = net(context, boxes, torch.tensor([1])).scene[0]
        alone = net(context[:1], boxes[:0], torch.zeros(0, dtype=torch.long)).scene[0]
    torch.testing.assert_close(alone, batched, rtol=1e-5, atol=1e-6)
    with torch.no_grad():  # the rounds matter: skipping U_scene gives another output
        net.rounds = 0
        skipped = net(context[:1], boxes[:0], torch.zeros(0, dtype=torch.long)).scene[0]
    assert (skipped - batched).abs().max() > 1e-3


def _split_setup():
    """Three frames; in-degrees 0 (a far actor, a lone actor), 1, 2 and 3 (neighbours=3, radius=6)."""
    g = torch.Generator().manual_seed(5)
    context = torch.randn(3, 6, *SCENE.shape, generator=g, dtype=torch.float64)
    xy = [[-3, 0], [-1, 1], [0, -1], [2, 0], [5, 2], [12, 12], [0, 0], [3, 1], [4, -4]]
    boxes = torch.zeros(len(xy), 5, dtype=torch.float64)
    boxes[:, :2] = torch.tensor(xy, dtype=torch.float64)
    boxes[:, 2] = torch.rand(len(xy), generator=g, dtype=torch.float64) * 6 - 3
    boxes[:, 3:] = 0.6
    return context, boxes, torch.tensor([0, 0, 0, 0, 0, 0, 1, 1, 2])


def _run(model: SAGNNHead, context, boxes, batch_idx, weights):
    model.zero_grad(set_to_none=True)
    ctx = context.clone().requires_grad_(True)
    out = model(ctx, boxes, batch_idx)
    loss = (out.motion.logits * weights).sum() + out.scene.sum()
    loss.backward()
    grads = {k: p.grad.clone() for k, p in model.named_parameters() if p.grad is not None}
    return out.motion.logits.detach(), out.scene.detach(), ctx.grad, grads


def _p_agg_float64(pmf, actor_grid, poses, batch_idx, scene_grid, num_frames):
    """Stand-in for ``aggregate_occupancy`` (which casts poses to float32): keeps dtype and gradient."""
    per_frame = pmf.new_zeros(num_frames, pmf.shape[1]).index_add(0, batch_idx, pmf.mean((2, 3)))
    return per_frame[..., None, None].expand(-1, -1, *scene_grid.shape).sigmoid()


@pytest.mark.parametrize(("dtype", "atol"), [(torch.float64, 1e-10), (torch.float32, 1e-5)])
@pytest.mark.parametrize("name", ["sagnn", "sagnn_no_scene"])
def test_shared_receiver_split_is_the_concatenated_form(name, dtype, atol, monkeypatch):
    """Receiver half of F_actor's 1st conv once per node + sender half per edge == the conv over the
    per-edge concatenation: same outputs and the same gradient for every parameter and the input.

    float64 runs the whole head but P_agg (a stand-in; the real one is float32 inside); float32 runs
    the real head, its tolerance relative to each tensor's largest entry (gradients reach ~100)."""
    import pedpnp.models.heads.sagnn as sagnn_module
    from pedpnp.models.layers import knn_radius_graph

    if dtype == torch.float64:
        monkeypatch.setattr(sagnn_module, "aggregate_occupancy", _p_agg_float64)
    model = head(name, neighbours=3, radius=6.0).train().to(dtype)
    context, boxes, batch_idx = (
        t.to(dtype) if t.is_floating_point() else t for t in _split_setup()
    )
    _, dst = knn_radius_graph(boxes[:, :2], batch_idx, 3, 6.0)
    degree = torch.bincount(dst, minlength=len(boxes))
    assert {0, 1, 2, 3} <= set(degree.tolist())  # varying in-degree, isolated receivers included
    weights = torch.randn(len(boxes), 3, *ACTOR.shape, generator=torch.Generator().manual_seed(1))
    weights = weights.to(dtype)

    calls = []
    hook = model.f_actor.net[0].register_forward_hook(lambda *_: calls.append(1))
    assert model.shared_receiver  # the default
    split = _run(model, context, boxes, batch_idx, weights)
    assert not calls  # the split path does not call the concatenated conv
    model.shared_receiver = False
    concat = _run(model, context, boxes, batch_idx, weights)
    assert calls  # ... and the reference does
    hook.remove()

    def close(a: torch.Tensor, b: torch.Tensor, what: str) -> None:
        scale = 1.0 if dtype == torch.float64 else max(1.0, b.abs().max().item())
        torch.testing.assert_close(a, b, rtol=0, atol=atol * scale, msg=what)

    for a, b, what in zip(split[:3], concat[:3], ("logits", "scene", "context grad"), strict=True):
        close(a, b, what)
    assert split[3].keys() == concat[3].keys() == dict(model.named_parameters()).keys()
    for k in split[3]:
        close(split[3][k], concat[3][k], k)
    assert split[3]["f_actor.net.0.weight"].abs().sum() > 0  # both halves are trained
    c = model.f_emb[-1][0].out_channels
    w_grad = split[3]["f_actor.net.0.weight"]
    assert w_grad[:, :c].abs().sum() > 0 and w_grad[:, c:].abs().sum() > 0


def test_shared_receiver_keeps_the_state_dict():
    """Same keys and shapes either way: checkpoints of one form load into the other unchanged."""
    split = head("sagnn", shared_receiver=True).state_dict()
    concat_model = head("sagnn", seed=1, shared_receiver=False)
    concat = concat_model.state_dict()
    assert list(split) == list(concat)
    assert all(split[k].shape == concat[k].shape for k in split)
    concat_model.load_state_dict(split, strict=True)
    assert all(torch.equal(concat_model.state_dict()[k], split[k]) for k in split)


def test_shared_receiver_is_configured_on_by_default():
    """conf/model/_base.yaml names the switch (every SA-GNN ablation config inherits it)."""
    import inspect
    from pathlib import Path

    from omegaconf import OmegaConf

    base = Path(__file__).resolve().parents[4] / "conf" / "model" / "_base.yaml"
    assert OmegaConf.load(base).shared_receiver is True
    assert inspect.signature(SAGNNHead).parameters["shared_receiver"].default is True
