"""``loss.scene_grad_to_actors``: one rule for whether the scene loss trains the actor forecasts
through P_agg, applied alike to SA-GNN, its FCN ablation and a baseline."""

from __future__ import annotations

import pytest
import torch
from tests.helpers.factories import make_batch, module_kwargs

from pedpnp.training.module import PnPModule

MULTIPATH = {
    "_target_": "pedpnp.models.heads.baselines.multipath.MultiPathHead",
    "state_channels": 8,
    "message_channels": 8,
    "actor_layers": 1,
}


def _module(name: str, grad: bool) -> PnPModule:
    if name == "sagnn":
        hp = module_kwargs(messages=True)
    else:
        hp = module_kwargs()
        if name == "multipath":
            hp["model"] = dict(MULTIPATH)
    hp["loss"] = {**hp["loss"], "scene_grad_to_actors": grad}
    return PnPModule(**hp)


def _norm(grads: tuple[torch.Tensor | None, ...]) -> float:
    return sum(float(g.abs().sum()) for g in grads if g is not None)


@pytest.mark.parametrize("name", ["sagnn", "fcn", "multipath"])
@pytest.mark.parametrize("grad", [True, False])
def test_the_scene_loss_reaches_the_actor_forecasts_iff_the_key_says(name, grad):
    torch.manual_seed(0)
    module = _module(name, grad)
    head = module.net.head
    assert head.scene_grad is grad
    module.train()
    batch = make_batch()
    out = head(module.net.backbone(batch.lidar, batch.map), batch.gt_boxes, batch.batch_idx)
    # parameters that reach the scene output only through the actor pmfs, i.e. through P_agg
    params = list((head if name == "multipath" else head.o_actor).parameters())
    scene = 0.0  # without the path and without a scene node, nothing of the scene output trains
    if out.scene.requires_grad:
        grads = torch.autograd.grad(out.scene.sum(), params, allow_unused=True, retain_graph=True)
        scene = _norm(grads)
    assert (scene > 0.0) if grad else (scene == 0.0)
    # the motion loss (the training module's: loss_world) trains them either way
    loss, _ = out.motion.loss_world(batch.gt_future, batch.gt_boxes[:, :3])
    assert _norm(torch.autograd.grad(loss.sum(), params, allow_unused=True)) > 0.0


def test_the_scene_node_still_learns_without_the_path_to_the_actors():
    torch.manual_seed(0)
    batch = make_batch()
    module = _module("sagnn", False)
    head = module.net.head
    out = head(module.net.backbone(batch.lidar, batch.map), batch.gt_boxes, batch.batch_idx)
    grads = torch.autograd.grad(out.scene.sum(), list(head.o_scene.parameters()))
    assert _norm(grads) > 0.0
