"""Checkpoints that load on their own: hyper-parameters, the operating point, the legacy upgrade,
and evaluate's checks of a checkpoint against the configured data."""

from __future__ import annotations

import io
import logging
from pathlib import Path
from types import SimpleNamespace

import lightning as L
import pytest
import torch
import yaml
from omegaconf import OmegaConf
from tests.helpers import factories
from tests.helpers.factories import make_batch, make_module

from pedpnp.cli import evaluate as ev
from pedpnp.training.checkpoint import is_legacy, upgrade_checkpoint
from pedpnp.training.curriculum import Curriculum
from pedpnp.training.module import PnPModule


def outputs(module: PnPModule) -> list[torch.Tensor]:
    """Every tensor of the network's prediction on the hand-made batch (eval mode)."""
    module.eval()
    with torch.no_grad():
        pred = module.net.predict(make_batch(seed=3))
    d, o = pred.detections, pred.output
    return [d.boxes, d.scores, d.batch_idx, o.scene, o.p_agg, o.motion.pmf()]


def identical(a: list[torch.Tensor], b: list[torch.Tensor]) -> bool:
    pairs = zip(a, b, strict=True)
    return len(a) == len(b) and all(x.shape == y.shape and torch.equal(x, y) for x, y in pairs)


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> tuple[Path, PnPModule]:
    """A tiny module trained one step by a Lightning Trainer (on detections: the curriculum and
    the operating point both matter) and saved by it, with an operating point set."""
    torch.manual_seed(0)
    module = make_module(
        Curriculum(warmup_steps=0, drop=0.0, start=0.5, floor=0.5),
        detection={"score_threshold": 0.0},
        seed=7,
    )
    loader = torch.utils.data.DataLoader([make_batch()], batch_size=None)
    trainer = L.Trainer(
        max_steps=1, accelerator="cpu", logger=False, enable_checkpointing=False,
        enable_progress_bar=False, enable_model_summary=False, limit_val_batches=0,
    )  # fmt: skip
    trainer.fit(module, train_dataloaders=loader)
    module.net.op_threshold.fill_(0.0123)
    path = tmp_path_factory.mktemp("ckpt") / "model.ckpt"
    trainer.save_checkpoint(path)
    return path, module


def test_hyperparameters_are_plain_config_values(trained):
    path, module = trained
    saved = torch.load(path, map_location="cpu", weights_only=True)
    hp = saved["hyper_parameters"]
    assert hp == dict(module.hparams) and hp["seed"] == 7
    assert yaml.safe_load(yaml.safe_dump(hp)) == hp  # dicts, lists, numbers, strings only
    assert all(k.startswith(("net.", "metrics.")) for k in saved["state_dict"])
    assert not is_legacy(saved)


def test_load_from_checkpoint_rebuilds_the_module_bit_for_bit(trained):
    path, module = trained
    loaded = PnPModule.load_from_checkpoint(path, map_location="cpu")
    assert loaded.op_threshold.item() == pytest.approx(0.0123) and not loaded.op_missing
    assert loaded.seed == 7 and loaded.curriculum == Curriculum(**module.hparams["curriculum"])
    assert identical(outputs(loaded), outputs(module))
    for (k, a), b in zip(module.state_dict().items(), loaded.state_dict().values(), strict=True):
        assert torch.equal(a.nan_to_num(), b.nan_to_num()), k


def legacy_files(path: Path, module: PnPModule, out: Path) -> tuple[Path, Path]:
    """An old-format checkpoint (no hyper-parameters, no ``net.`` prefix) of ``path`` and the
    ``config.yaml`` of its run, written with the targets of the old package layout."""
    state = torch.load(path, map_location="cpu", weights_only=True)
    old = {k: v for k, v in state.items() if k not in ("hyper_parameters", "hparams_name")}
    old["state_dict"] = {k.removeprefix("net."): v for k, v in state["state_dict"].items()}
    assert is_legacy(old)
    hp = module.hparams
    g = hp["input_grid"]
    config = {
        "seed": hp["seed"],
        "nan_policy": hp["nan_policy"],
        "match_radius": hp["match_radius"],
        "optim": {"lr": hp["lr"]},
        "detection": hp["detection"],
        "metrics": {"ap_thresholds": [0.3, 0.5], "recall_point": 0.7},
        "grid": {**g, "horizon": 1.0, "dt": 0.5},  # T = 2
        "actor_grid": {"height": 8, "width": 8, "resolution": 0.5, "offset_x": 0.0},
        "backbone": {**hp["backbone"], "_partial_": True},
        "model": {**hp["model"], "_target_": "pedpnp.models.sagnn.SAGNNHead", "_partial_": True},
        "loss": {
            "weights": {"_target_": "pedpnp.losses.LossWeights", "scene": 0.5},
            "hard_negative_ratio": 3.0,
            "reduction": "mean",
        },
        "curriculum": {"_target_": "pedpnp.lit.curriculum.Curriculum", **hp["curriculum"]},
    }
    out.mkdir(parents=True, exist_ok=True)
    torch.save(old, out / "model.ckpt")
    OmegaConf.save(OmegaConf.create(config), out / "config.yaml")
    return out / "model.ckpt", out / "config.yaml"


def test_an_upgraded_legacy_checkpoint_loads_and_predicts_identically(trained, tmp_path):
    path, module = trained
    old, config = legacy_files(path, module, tmp_path / "run")
    new = upgrade_checkpoint(old, config, tmp_path / "upgraded.ckpt")
    loaded = PnPModule.load_from_checkpoint(new, map_location="cpu")
    assert identical(outputs(loaded), outputs(module))
    assert loaded.op_threshold.item() == pytest.approx(0.0123) and loaded.seed == 7
    hp = loaded.hparams
    for key in ("input_grid", "actor_grid", "lidar_channels", "map_channels", "num_steps"):
        assert hp[key] == module.hparams[key], key
    assert hp["model"]["_target_"] == "pedpnp.models.heads.sagnn.SAGNNHead"
    assert hp["curriculum"]["_target_"] == "pedpnp.training.curriculum.Curriculum"
    with pytest.raises(ValueError, match="already in the current format"):
        upgrade_checkpoint(new, config, tmp_path / "again.ckpt")


def test_evaluate_upgrades_a_legacy_checkpoint_and_says_so(trained, tmp_path, caplog):
    path, module = trained
    old, config = legacy_files(path, module, tmp_path / "run")
    (tmp_path / "run" / "checkpoints").mkdir()
    nested = tmp_path / "run" / "checkpoints" / "last.ckpt"
    old.rename(nested)  # config.yaml one folder up
    cfg = OmegaConf.create({"ckpt": str(nested)})
    found, _, train_cfg = ev.resolve_checkpoint(cfg, tmp_path)
    assert train_cfg == config.resolve()
    with caplog.at_level(logging.INFO):
        data, hparams = ev.current_checkpoint(found, train_cfg)
    assert sum("upgraded legacy checkpoint" in r.message for r in caplog.records) == 1
    assert hparams["seed"] == 7 and data != found.read_bytes()
    upgraded = PnPModule.load_from_checkpoint(io.BytesIO(data), weights_only=True)
    assert identical(outputs(upgraded), outputs(module))
    with pytest.raises(ev.EvaluateConfigError, match=r"no training config\.yaml"):
        ev.current_checkpoint(found, None)
    assert ev.current_checkpoint(path, None) == (path.read_bytes(), dict(module.hparams))


def test_a_checkpoint_without_the_operating_point_loads_with_nan(trained, tmp_path):
    path, _ = trained
    state = torch.load(path, map_location="cpu", weights_only=True)
    del state["state_dict"]["net.op_threshold"]
    torch.save(state, tmp_path / "old.ckpt")
    loaded = PnPModule.load_from_checkpoint(tmp_path / "old.ckpt")
    assert loaded.op_missing and loaded.op_threshold.isnan()


def test_evaluation_settings_come_from_the_config_and_the_architecture_from_the_checkpoint(
    trained,
):
    path, module = trained
    cfg = OmegaConf.create(
        {
            "detection": {"score_threshold": 0.3, "operating_point": "fixed", "header_width": 999},
            "match_radius": 1.0,
            "metrics": {"recall_point": 0.5},
        }
    )
    over = ev.evaluation_overrides(cfg, dict(module.hparams))
    assert over["detection"]["header_width"] == module.hparams["detection"]["header_width"]
    loaded = PnPModule.load_from_checkpoint(path, **over)
    det = loaded.net.detection
    assert (det.score_threshold, det.operating_point, loaded.match_radius) == (0.3, "fixed", 1.0)
    assert loaded.metric_cfg["recall_point"] == 0.5


def test_evaluate_refuses_data_the_checkpoint_does_not_fit(trained):
    _, module = trained
    net = module.net
    fits = SimpleNamespace(
        input_grid=net.input_grid,
        scene_grid=net.scene_grid,
        num_steps=net.num_steps,
        voxelizer=SimpleNamespace(channels=net.lidar_channels),
        map_channels=net.map_channels,
    )
    ev.check_fits(module, fits)
    wider = factories.INPUT.scaled(2)
    other = SimpleNamespace(**{**vars(fits), "input_grid": wider, "num_steps": 6})
    with pytest.raises(ValueError) as err:
        ev.check_fits(module, other)
    msg = str(err.value)
    assert f"input grid: checkpoint {net.input_grid}, data {wider}" in msg
    assert "number of future steps: checkpoint 2, data 6" in msg
    assert "channels" not in msg


def test_pedpnp_checkpoints_are_sealed_weights_only_and_verified_on_resume(tmp_path):
    """What the trainer of pedpnp.train writes (AtomicCheckpointIO) needs nothing beyond torch's
    weights-only set, carries its content hash, and is read back through the same safe loader;
    a flipped bit in its weights is refused where Lightning restores it."""
    from tests.unit.core.test_checkpoint_file import flip_byte_in_tensor_data

    from pedpnp.core.checkpoint_file import DIGEST_KEY, CorruptCheckpointError, content_digest
    from pedpnp.training.callbacks import AtomicCheckpointIO

    torch.manual_seed(0)
    module = make_module(seed=1)
    loader = torch.utils.data.DataLoader([make_batch()], batch_size=None)

    def trainer(steps: int) -> L.Trainer:
        return L.Trainer(
            max_steps=steps, accelerator="cpu", logger=False, enable_checkpointing=False,
            enable_progress_bar=False, enable_model_summary=False, limit_val_batches=0,
            plugins=[AtomicCheckpointIO()],
        )  # fmt: skip

    first = trainer(1)
    first.fit(module, train_dataloaders=loader)
    path = tmp_path / "last.ckpt"
    first.save_checkpoint(path)
    assert torch.serialization.get_unsafe_globals_in_checkpoint(path) == []
    saved = torch.load(path, map_location="cpu", weights_only=True)
    assert saved[DIGEST_KEY] == content_digest(saved)
    trainer(2).fit(make_module(seed=1), train_dataloaders=loader, ckpt_path=path)  # resumes
    flip_byte_in_tensor_data(path)
    with pytest.raises(CorruptCheckpointError, match=str(path)):
        trainer(2).fit(make_module(seed=1), train_dataloaders=loader, ckpt_path=path)


def test_evaluate_refuses_an_unsafe_and_a_damaged_checkpoint_before_building_anything(
    trained, tmp_path
):
    from tests.unit.core.test_checkpoint_file import flip_byte_in_tensor_data, malicious

    from pedpnp.core.checkpoint_file import save_checkpoint
    from pedpnp.data.cache import DataFileError

    evil, marker = malicious(tmp_path)
    with pytest.raises(ev.EvaluateConfigError, match=f"{evil}: refused: .*io.open"):
        ev.current_checkpoint(evil, None)
    assert not marker.exists()
    good = save_checkpoint(torch.load(trained[0], weights_only=True), tmp_path / "good.ckpt")
    data, hparams = ev.current_checkpoint(good, None)
    assert data == good.read_bytes() and hparams["seed"] == 7
    flip_byte_in_tensor_data(good)
    with pytest.raises(DataFileError, match=f"{good}: content hash mismatch"):
        ev.current_checkpoint(good, None)
