"""The LightningModule on hand-made batches: overfitting, empty frames, evaluation path."""

import math
from pathlib import Path

import pytest
import torch
from tests.helpers.factories import make_batch, make_module

from pedpnp.data.types import Batch
from pedpnp.models.detection import Detections
from pedpnp.training.curriculum import Curriculum
from pedpnp.training.module import PnPModule


def test_overfits_one_fixed_batch():
    torch.manual_seed(0)
    module = make_module()
    batch = make_batch()
    opt = torch.optim.Adam(module.parameters(), lr=3e-3)
    losses = []
    for _ in range(80):
        opt.zero_grad()
        loss = module.training_step(batch, 0)
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0] / 4, (losses[0], losses[-1])


def test_gradients_reach_the_backbone_through_roi_align():
    module = make_module()
    batch = make_batch()
    context = module.net.backbone(batch.lidar, batch.map)
    context.retain_grad()
    out = module.net.head(context, batch.gt_boxes, batch.batch_idx)
    nll, inside = out.motion.nll_world(batch.gt_future, batch.gt_boxes[:, :3])
    nll[inside].sum().backward()
    assert context.grad.abs().sum() > 0
    assert module.net.backbone.lidar.blocks[0].body[0][0].weight.grad.abs().sum() > 0


def test_frames_without_pedestrians_train_and_evaluate():
    module = make_module(Curriculum(warmup_steps=0, drop=0.0, start=0.0, floor=0.0))
    batch = make_batch(actors_per_frame=(0, 0))
    loss = module.training_step(batch, 0)
    assert torch.isfinite(loss)
    loss.backward()
    module.eval()
    with torch.no_grad():
        module.validation_step(batch, 0)
    module.on_validation_epoch_end = lambda: None  # no trainer to log into
    out = module.metrics["val"]["scene"].compute()
    # no occupied pixel: AP is undefined, reported as NaN (a 0 would read as "found nothing")
    assert out["avg_map"].isnan() and out["ap_per_step"].isnan().all()


def test_training_on_detections_uses_matched_targets():
    module = make_module(Curriculum(warmup_steps=0, drop=0.0, start=0.0, floor=0.0))
    batch = make_batch()
    with torch.no_grad():
        context = module.net.backbone(batch.lidar, batch.map)
        scores, offsets = module.net.detector(context)
    # plant confident detections exactly at the truths of frame 0 only
    grid = module.scene_grid
    scores = torch.full_like(scores, -10.0)
    sel = batch.batch_idx == 0
    rc = grid.pixel_index(batch.gt_boxes[sel, :2])
    scores[0, rc[:, 0], rc[:, 1]] = 10.0
    centres = grid.cell_centres()[rc[:, 0], rc[:, 1]]
    offsets = torch.zeros_like(offsets)
    offsets[0, 0, rc[:, 0], rc[:, 1]] = (batch.gt_boxes[sel, 0] - centres[:, 0]) / grid.resolution
    offsets[0, 1, rc[:, 0], rc[:, 1]] = (batch.gt_boxes[sel, 1] - centres[:, 1]) / grid.resolution
    offsets[0, 3] = 1.0
    boxes, frames, future, valid = module._training_boxes(batch, scores, offsets)
    assert (frames == 0).all() and len(boxes) == int(sel.sum())
    d = torch.cdist(boxes[:, :2], batch.gt_boxes[sel, :2]).argmin(1)
    assert torch.allclose(future, batch.gt_future[sel][d])
    assert valid.all()


def planted(module: PnPModule, batch: Batch, scores: list[float]) -> None:
    """Make ``module.net.detect`` return one box on each truth, with ``scores`` (in truth order)."""

    def detect(_scores, _offsets):
        return Detections(batch.gt_boxes.clone(), torch.tensor(scores), batch.batch_idx.clone())

    module.net.detect = detect


class Recorder(torch.nn.Module):
    """Wraps the head and records the scores-free box sets it is given."""

    def __init__(self, head: torch.nn.Module) -> None:
        super().__init__()
        self.head, self.seen = head, []

    def forward(self, context, boxes, batch_idx):
        self.seen.append(boxes.clone())
        return self.head(context, boxes, batch_idx)


def test_evaluation_cuts_detections_at_the_validation_operating_point():
    module = make_module().eval()
    batch = make_batch()  # 5 detectable truths
    planted(module, batch, [0.9, 0.8, 0.7, 0.6, 0.3])
    module.net.head = Recorder(module.net.head)
    with torch.no_grad():
        module._eval_step(batch, "val")  # first pass: no threshold yet, everything feeds the head
    assert len(module.net.head.seen[-1]) == 5
    values, _ = module.summary("val")
    assert values["op_found"] == 0.0 and values["op_threshold"] == pytest.approx(0.05)
    assert values["det_recall_point_threshold"] == pytest.approx(0.6)  # 4 of 5 >= 70 %
    module.update_operating_point(values)
    assert float(module.op_threshold) == pytest.approx(0.6)
    for m in module.metrics["test"].values():
        m.reset()
    with torch.no_grad():
        module._eval_step(batch, "test")
    assert len(module.net.head.seen[-1]) == 4  # the 0.3 detection no longer reaches the head
    values, _ = module.summary("test")
    assert values["op_found"] == 1.0 and values["op_threshold"] == pytest.approx(0.6)
    assert values["op_recall"] == pytest.approx(0.8) and values["op_precision"] == 1.0
    assert values["op_detections_per_frame"] == pytest.approx(2.0)
    assert values["motion_count"] == 4 and values["motion_recall"] == pytest.approx(0.8)
    assert values["det_ap_0.5"] == pytest.approx(1.0)  # detection AP sees every detection
    assert values["missed_pedestrians"] == 1  # the cut one is missed at the operating point
    # a checkpoint carries the threshold
    assert float(module.state_dict()["net.op_threshold"]) == pytest.approx(0.6)


def test_fixed_operating_point_keeps_every_detection():
    module = make_module(detection={"operating_point": "fixed"}).eval()
    batch = make_batch()
    planted(module, batch, [0.9, 0.8, 0.7, 0.6, 0.3])
    module.op_threshold.fill_(0.65)  # ignored under `fixed`
    module.net.head = Recorder(module.net.head)
    with torch.no_grad():
        module._eval_step(batch, "test")
    assert len(module.net.head.seen[-1]) == 5
    values, _ = module.summary("test")
    assert values["op_found"] == 0.0
    assert values["motion_threshold"] == pytest.approx(0.6)  # its own recall point, as before


def test_unreached_recall_point_keeps_everything_and_says_so(caplog):
    module = make_module().eval()
    batch = make_batch()
    planted(module, batch, [0.9, 0.8, 0.7, 0.6, 0.3])
    module.net.detect = lambda s, o: Detections(batch.gt_boxes[:2], torch.tensor([0.9, 0.8]),
                                            batch.batch_idx[:2])  # fmt: skip
    with torch.no_grad():
        module._eval_step(batch, "val")
    values, _ = module.summary("val")
    with caplog.at_level("WARNING"):
        module.update_operating_point(values)
        module.update_operating_point(values)
    assert module.op_threshold.isnan() and module.operating_threshold() == pytest.approx(0.05)
    assert sum("did not reach recall" in r.message for r in caplog.records) == 1  # once


def test_ground_truth_frames_feed_only_detectable_pedestrians_by_default():
    batch = make_batch()
    batch.gt_num_points[0] = 0  # an invisible pedestrian
    context_scores = torch.zeros(2, 8, 8)
    offsets = torch.zeros(2, 4, 8, 8)
    module = make_module()  # ground truth only, gt_boxes=detectable
    boxes, *_ = module._training_boxes(batch, context_scores, offsets)
    assert len(boxes) == 4
    module = make_module(Curriculum(warmup_steps=0, drop=0.0, floor=1.0, gt_boxes="all"))
    boxes, *_ = module._training_boxes(batch, context_scores, offsets)
    assert len(boxes) == 5


def test_training_detections_are_cut_at_the_operating_point():
    module = make_module(Curriculum(warmup_steps=0, drop=0.0, start=0.0, floor=0.0))
    batch = make_batch()
    planted(module, batch, [0.9, 0.8, 0.7, 0.6, 0.3])
    module.op_threshold.fill_(0.65)
    boxes, *_ = module._training_boxes(batch, torch.zeros(2, 8, 8), torch.zeros(2, 4, 8, 8))
    assert len(boxes) == 3


def test_fit_start_fits_scheduled_sampling_to_the_run():
    from types import SimpleNamespace

    module = make_module(Curriculum(fit_fraction=0.7))
    module._trainer = SimpleNamespace(estimated_stepping_batches=800)
    module.on_fit_start()
    c = module.curriculum
    assert (c.warmup_steps, c.step_every, c.floor_step) == (100, 50, 550)
    assert c.gt_share(799) == 0.0  # the run ends on detections only


def test_module_defaults_are_the_configs():
    """Defaults live in conf/; the module may repeat them, but only equal."""
    import inspect

    from omegaconf import OmegaConf

    from pedpnp.core.paths import CONF_DIR
    from pedpnp.training.module import METRIC_DEFAULTS

    conf = OmegaConf.load(CONF_DIR / "config.yaml")
    metrics = OmegaConf.to_container(conf.metrics)
    metrics.pop("dt")  # ${data.spec.dt}: the data's
    metrics.pop("occupancy_radius")  # ${data.occupancy_radius}: the data's
    defaults = dict(METRIC_DEFAULTS, ap_thresholds=list(METRIC_DEFAULTS["ap_thresholds"]))
    assert defaults.pop("dt") is None  # no step length known: figure labels in steps
    assert defaults.pop("occupancy_radius") is None  # the metrics' own default radius
    assert defaults == metrics
    params = inspect.signature(PnPModule).parameters
    adam = OmegaConf.load(CONF_DIR / "optim" / "adam.yaml")  # the default optim group
    assert params["lr"].default == adam.lr
    assert params["optim"].default is None and params["scheduler"].default is None  # = adam, none
    assert params["match_radius"].default == conf.match_radius
    assert params["nan_policy"].default == conf.nan_policy
    assert params["seed"].default == conf.seed


def test_the_best_checkpoint_holds_its_own_epochs_validation_threshold(tmp_path):
    """Through Lightning's real hook order (the module's validation-epoch end, then
    ModelCheckpoint): the best checkpoint's ``op_threshold`` is the recall-point threshold of the
    validation pass that made it best, not a later pass's, and the test of it applies that one."""
    import lightning as L
    from lightning.pytorch.callbacks import ModelCheckpoint

    class Record(L.Callback):
        def __init__(self) -> None:
            self.taus: list[float] = []
            self.scores: list[float] = []

        def on_validation_end(self, trainer, pl_module) -> None:
            if not trainer.sanity_checking:
                scalars = pl_module.results["val"]["scalars"]
                self.taus.append(scalars["det_recall_point_threshold"])
                self.scores.append(float(trainer.callback_metrics["val/scene_avg_map"]))

    torch.manual_seed(0)
    module = make_module(
        Curriculum(warmup_steps=0, drop=0.0, start=0.5, floor=0.5),
        detection={"score_threshold": 0.0},
        metrics={"recall_point": 0.3},
    )
    batches = [make_batch(seed=s) for s in range(3)]
    loader = torch.utils.data.DataLoader(batches, batch_size=None)
    record = Record()
    best = ModelCheckpoint(dirpath=tmp_path, monitor="val/scene_avg_map", mode="max", save_top_k=1)
    trainer = L.Trainer(
        max_epochs=4, accelerator="cpu", logger=False, enable_progress_bar=False,
        enable_model_summary=False, callbacks=[record, best], num_sanity_val_steps=0,
    )  # fmt: skip
    trainer.fit(module, train_dataloaders=loader, val_dataloaders=loader)
    assert len(record.taus) == 4 and all(math.isfinite(t) for t in record.taus)
    assert len(set(record.taus)) == 4  # the passes differ, so the check below can tell them apart
    epoch = max(range(4), key=lambda e: (record.scores[e], -e))  # ModelCheckpoint keeps the first
    saved = PnPModule.load_from_checkpoint(best.best_model_path, weights_only=True)
    assert saved.op_threshold.item() == pytest.approx(record.taus[epoch], abs=1e-7)
    assert f"epoch={epoch}-" in Path(best.best_model_path).name
    trainer.test(module, dataloaders=loader, ckpt_path="best", verbose=False)
    assert module.results["test"]["scalars"]["op_threshold"] == pytest.approx(record.taus[epoch])
