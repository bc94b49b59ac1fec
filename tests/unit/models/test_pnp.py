"""PnPNet, the whole network as a plain nn.Module: a batch through it without Lightning."""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import torch
from omegaconf import OmegaConf
from tests.helpers import factories
from tests.helpers.factories import module_kwargs

from pedpnp.core.geometry import BEVGrid
from pedpnp.core.paths import CONF_DIR
from pedpnp.models.detection import DetectionConfig
from pedpnp.models.pnp import PnPNet, Prediction


def make_net(**detection) -> PnPNet:
    kw = module_kwargs(detection=detection)
    return PnPNet(
        backbone=kw["backbone"],
        head=kw["model"],
        input_grid=factories.INPUT,
        actor_grid=factories.ACTOR,
        lidar_channels=3,
        map_channels=2,
        num_steps=factories.T,
        detection=kw["detection"],
    )


def test_a_batch_runs_through_the_network_with_the_expected_shapes(tiny_batch):
    torch.manual_seed(0)
    net = make_net(score_threshold=0.0).eval()
    batch = tiny_batch
    with torch.no_grad():
        pred = net.predict(batch)
    assert isinstance(pred, Prediction)
    det, out = pred.detections, pred.output
    d = det.boxes.shape[0]
    assert det.boxes.shape == (d, 5) and det.scores.shape == (d,) and det.batch_idx.shape == (d,)
    assert 0 < d <= 2 * net.detection.max_detections
    assert out.scene.shape == (batch.num_frames, factories.T, *net.scene_grid.shape)
    assert out.p_agg.shape == out.scene.shape
    assert out.motion.pmf().shape[:2] == (d, factories.T)
    assert net.scene_grid == factories.INPUT.scaled(4)
    assert torch.equal(pred.detections_all.scores, det.scores)  # no operating point found yet


def test_the_operating_point_cuts_what_the_head_sees(tiny_batch):
    torch.manual_seed(0)
    net = make_net(score_threshold=0.0).eval()
    batch = tiny_batch
    with torch.no_grad():
        everything = net.predict(batch).detections_all
        tau = float(everything.scores.median())
        net.op_threshold.fill_(tau)
        pred = net.predict(batch)
    assert net.operating_threshold() == tau
    assert (pred.detections.scores >= tau).all()
    assert len(pred.detections.scores) == int((everything.scores >= tau).sum())
    assert pred.output.motion.pmf().shape[0] == len(pred.detections.scores)
    fixed = make_net(score_threshold=0.0, operating_point="fixed")
    fixed.op_threshold.fill_(tau)
    assert fixed.operating_threshold() == 0.0  # `fixed` ignores the found threshold


def test_the_network_imports_neither_lightning_nor_training_code():
    code = f"""
import sys, torch
from pedpnp.core.geometry import BEVGrid
from pedpnp.models.pnp import PnPNet
kw = {module_kwargs()!r}
grids = BEVGrid(**kw["input_grid"]), BEVGrid(**kw["actor_grid"])
net = PnPNet(kw["backbone"], kw["model"], *grids, 3, 2, 2, kw["detection"]).eval()
net(torch.zeros(2, 3, 32, 32), torch.zeros(2, 2, 32, 32))
bad = [m for m in sys.modules if m.split(".")[0] in ("lightning", "hydra")
       or m.startswith(("pedpnp.training", "pedpnp.metrics", "pedpnp.cli"))]
assert not bad, bad
"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-2000:]


def test_detection_defaults_are_the_configs():
    """Defaults live in conf/config.yaml; DetectionConfig may repeat them, but only equal."""
    conf = OmegaConf.to_container(OmegaConf.load(CONF_DIR / "config.yaml").detection)
    conf["box_size"] = tuple(conf["box_size"])
    assert dataclasses.asdict(DetectionConfig()) == conf


def test_callables_build_the_network_too():
    from pedpnp.models.backbone import TwoStreamBackbone
    from pedpnp.models.heads.sagnn import SAGNNHead

    kw = module_kwargs()
    backbone = {k: v for k, v in kw["backbone"].items() if k != "_target_"}
    head = {k: v for k, v in kw["model"].items() if k != "_target_"}
    net = PnPNet(
        lambda **a: TwoStreamBackbone(**backbone, **a),
        lambda **a: SAGNNHead(**head, **a),
        BEVGrid(-6.4, 6.4, -6.4, 6.4, 0.4),
        factories.ACTOR,
        3,
        2,
        factories.T,
    )
    assert net.detection == DetectionConfig()
    assert isinstance(net.head, SAGNNHead)
