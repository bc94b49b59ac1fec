"""FigureLogger: the qualitative panels of test passes and the validation figures into MLflow."""

from __future__ import annotations

from types import SimpleNamespace

import lightning as L
import mlflow
import torch
from lightning.pytorch.loggers import MLFlowLogger
from tests.helpers.factories import make_batch, make_module

from pedpnp.training.callbacks import FigureLogger


def loader(n: int = 2) -> torch.utils.data.DataLoader:
    return torch.utils.data.DataLoader([make_batch(seed=i) for i in range(n)], batch_size=None)


def trainer(*callbacks, logger=False, epochs: int = 1) -> L.Trainer:
    return L.Trainer(
        max_epochs=epochs, accelerator="cpu", logger=logger, enable_checkpointing=False,
        enable_progress_bar=False, enable_model_summary=False, num_sanity_val_steps=0,
        callbacks=list(callbacks),
    )  # fmt: skip


def test_a_test_pass_keeps_the_first_frames_as_panels():
    torch.manual_seed(0)
    module = make_module(detection={"score_threshold": 0.0})
    figures = FigureLogger(num_panels=3, test=True)
    trainer(figures).test(module, dataloaders=loader(), verbose=False)
    panels = figures.panels["test"]
    assert len(panels) == 3  # two frames of the first batch, one of the second
    first = panels[0]
    assert first["scene"].shape == (2, 8, 8) and first["lidar"].shape == (32, 32)
    assert len(first["det_boxes"]) == len(first["det_scores"]) == len(first["pmf"])
    assert first["title"] == "frame 0"
    result = figures.result(module, "test")
    assert set(result) == {"scalars", "curves", "panels"} and result["panels"] is panels
    off = FigureLogger()  # test=False: nothing kept
    trainer(off).test(module, dataloaders=loader(), verbose=False)
    assert off.panels["test"] == []


def test_the_figure_schedule():
    fl = FigureLogger(every_n_epochs=2)
    module = SimpleNamespace(metric_cfg={"figures_every_n_epochs": 0})

    def wants(epoch, every=None, max_epochs=4, sanity=False, zero=True):
        fl.every_n_epochs = every
        t = SimpleNamespace(
            is_global_zero=zero, sanity_checking=sanity, current_epoch=epoch, max_epochs=max_epochs
        )
        return fl._wants(t, module, "val")

    assert [wants(e, every=2) for e in range(4)] == [False, True, False, True]
    assert [wants(e) for e in range(4)] == [False, False, False, True]  # module's 0: last only
    assert not wants(3, every=-1) and not wants(3, sanity=True) and not wants(3, zero=False)


def test_validation_figures_go_to_the_mlflow_run(tmp_path):
    torch.manual_seed(0)
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    logger = MLFlowLogger(experiment_name="t", tracking_uri=uri, artifact_location=str(tmp_path))
    module = make_module(detection={"score_threshold": 0.0}, metrics={"num_panels": 1})
    figures = FigureLogger()  # the module's schedule: the last epoch
    trainer(figures, logger=logger, epochs=2).fit(module, loader(1), loader(1))
    client = mlflow.MlflowClient(tracking_uri=uri)
    names = {f.path for f in client.list_artifacts(logger.run_id, "figures/val")}
    assert names == {"figures/val/epoch001"}
    pngs = {f.path.rsplit("/", 1)[1] for f in client.list_artifacts(logger.run_id, names.pop())}
    assert {"pr_scene.png", "reliability.png", "bev_00.png"} <= pngs
    assert len(figures.panels["val"]) == 1
