"""In-process reliability checks on a tiny model and in-memory data (seconds): exact mid-epoch
resume, NaN/Inf policies, SIGTERM, atomic checkpoint writes, the resumable training order."""

from __future__ import annotations

import json
import logging
import os
import signal
import sqlite3

import lightning as L
import mlflow
import numpy as np
import pytest
import torch
from lightning.pytorch.utilities.exceptions import SIGTERMException
from tests.helpers.factories import make_module

import pedpnp.training.module as module_mod
from pedpnp.data.datamodule import CachedDataModule, EpochSampler, FrameDataset
from pedpnp.data.simtown import MAP_CHANNELS
from pedpnp.data.types import RawFrame
from pedpnp.runs.logger import ResilientMLFlowLogger, ensure_experiment, import_offline
from pedpnp.training.callbacks import (
    AtomicCheckpointIO,
    NonFiniteLossError,
    ResumeCheckpoint,
    StepSeeds,
)
from pedpnp.training.curriculum import Curriculum
from pedpnp.training.module import PnPModule

SIM = dict(x_min=-6.4, x_max=6.4, y_min=-6.4, y_max=6.4, resolution=0.4, num_sweeps=1)
SIM.update(horizon=1.0, dt=0.5)
VOXEL = dict(z_min=0.0, z_max=1.2, z_res=0.4)
T = 2


def same(a: torch.Tensor, b: torch.Tensor) -> bool:
    """Equal values, NaN equal to NaN (the operating-point buffer is NaN until one is found)."""
    return (
        a.shape == b.shape
        and torch.equal(a.isnan(), b.isnan())
        and torch.equal(a.nan_to_num(), b.nan_to_num())
    )


def raw_frame(rng: np.random.Generator, n: int) -> RawFrame:
    xy = rng.uniform(-4, 4, (n, 2))
    heading = rng.uniform(-3, 3, n)
    vel = np.stack([np.cos(heading), np.sin(heading)], -1)
    future = xy[:, None] + 0.5 * np.arange(1, T + 1)[None, :, None] * vel[:, None]
    points = np.concatenate(
        [xy.repeat(20, 0) + rng.normal(0, 0.1, (20 * n, 2)), rng.uniform(0, 1.2, (20 * n, 2))], 1
    )
    points[:, 3] = 0
    boxes = np.concatenate([xy, heading[:, None], np.full((n, 2), 0.6)], 1)
    return RawFrame(
        points=points.astype(np.float32),
        map=(rng.random((len(MAP_CHANNELS), 32, 32)) > 0.5).astype(np.uint8),
        gt_boxes=boxes.astype(np.float32),
        gt_future=future.astype(np.float32),
        gt_future_valid=np.ones((n, T), bool),
        gt_num_points=np.full(n, 20, np.int32),
    )


class TinyData(CachedDataModule):
    """The real training loader and order machinery over frames held in memory."""

    def __init__(self, num_frames: int = 8, batch_size: int = 2) -> None:
        super().__init__(SIM, VOXEL, 4, 0.3, batch_size, 0, 1)
        rng = np.random.default_rng(0)
        frames = [raw_frame(rng, int(rng.integers(1, 4))) for _ in range(num_frames)]
        self.datasets["train"] = FrameDataset(frames, self.voxelizer, self.scene_grid)
        self.splits = {"train": None}

    def prepare_data(self) -> None:
        pass


def tiny_module(nan_policy: str = "stop") -> PnPModule:
    data = TinyData()
    return make_module(
        # the share of ground-truth boxes falls every step: random per-frame draws in every step
        Curriculum(warmup_steps=0, step_every=1, drop=0.1, start=0.9, floor=0.1),
        width=4,
        header_layers=1,
        nan_policy=nan_policy,
        input_grid=data.input_grid,
        lidar_channels=data.voxelizer.channels,
        map_channels=len(MAP_CHANNELS),
    )


def trainer(tmp_path, *callbacks, epochs: int = 2, every: int = 1) -> L.Trainer:
    return L.Trainer(
        max_epochs=epochs,
        accelerator="cpu",
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        num_sanity_val_steps=0,
        limit_val_batches=0,
        callbacks=[StepSeeds(0), ResumeCheckpoint(tmp_path, every), *callbacks],
        plugins=[AtomicCheckpointIO()],
    )


class KilledError(Exception):
    """Stands in for SIGKILL: the run stops where it is, nothing else is saved."""


class Interrupt(L.Callback):
    """Raise :class:`KilledError` at the start of train batch ``at``."""

    def __init__(self, at: int) -> None:
        self.at, self.seen = at, 0

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
        if self.seen == self.at:
            raise KilledError
        self.seen += 1


def fit(tmp_path, *callbacks, ckpt=None, module=None, **kw) -> PnPModule:
    torch.manual_seed(0)
    module = module or tiny_module()
    data = TinyData()
    data.seed = 0
    trainer(tmp_path, *callbacks, **kw).fit(module, datamodule=data, ckpt_path=ckpt)
    return module


@pytest.mark.parametrize("kill_at", [2, 5])  # mid-epoch 0, mid-epoch 1 (4 batches per epoch)
def test_mid_epoch_resume_is_exact(tmp_path, kill_at):
    ref = fit(tmp_path / "ref")
    with pytest.raises(KilledError):
        fit(tmp_path / "run", Interrupt(kill_at))
    last = tmp_path / "run" / "last.ckpt"
    saved = torch.load(last, weights_only=True)
    assert saved["global_step"] == kill_at and saved["TinyData"]["batches"] == kill_at % 4
    torch.manual_seed(12345)  # a different global RNG state must not matter
    resumed = fit(tmp_path / "run", ckpt=str(last), module=tiny_module())
    assert resumed.global_step == ref.global_step == 8
    for (name, a), b in zip(ref.state_dict().items(), resumed.state_dict().values(), strict=True):
        assert same(a, b), name


class SaveAtEpochEnd(L.Callback):
    """``epoch_end.ckpt`` after epoch 0's last batch, where ModelCheckpoint saves ``last.ckpt``
    after validation; then :class:`KilledError` at the next batch."""

    def __init__(self, folder) -> None:
        self.path = folder / "epoch_end.ckpt"

    def on_train_epoch_end(self, trainer, pl_module):
        if trainer.current_epoch == 0:
            trainer.save_checkpoint(self.path)

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
        if self.path.is_file():
            raise KilledError


def test_resume_from_an_epoch_end_checkpoint_is_exact(tmp_path):
    """Lightning resumes such a checkpoint in the next epoch and sets the sampler's epoch before
    iterating; that epoch must start whole (not be taken as the one whose batches were done)."""
    ref = fit(tmp_path / "ref")
    (tmp_path / "run").mkdir()
    with pytest.raises(KilledError):
        fit(tmp_path / "run", SaveAtEpochEnd(tmp_path / "run"), every=0)
    ckpt = tmp_path / "run" / "epoch_end.ckpt"
    assert torch.load(ckpt, weights_only=True)["global_step"] == 4
    torch.manual_seed(12345)
    resumed = fit(tmp_path / "run", ckpt=str(ckpt), module=tiny_module(), every=0)
    assert resumed.global_step == ref.global_step == 8
    for (name, a), b in zip(ref.state_dict().items(), resumed.state_dict().values(), strict=True):
        assert same(a, b), name


def _nan_on_call(monkeypatch, bad_call: int) -> None:
    calls = {"n": 0}
    real = module_mod.motion_nll_loss

    def patched(*args, **kwargs):
        out = real(*args, **kwargs)
        calls["n"] += 1
        return out * float("nan") if calls["n"] == bad_call else out

    monkeypatch.setattr(module_mod, "motion_nll_loss", patched)


def test_nan_stop_names_term_and_step_and_saves_last_good_state(tmp_path, monkeypatch):
    _nan_on_call(monkeypatch, 3)  # the third training step: global step 2

    class Snapshot(L.Callback):
        def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
            self.state = {k: v.clone() for k, v in pl_module.state_dict().items()}

    snap = Snapshot()
    with pytest.raises(NonFiniteLossError) as err:
        fit(tmp_path, snap, every=0)
    msg = str(err.value)
    assert "term 'pred' = nan at global step 2" in msg and "nan_policy=stop" in msg
    assert "\n" not in msg
    saved = torch.load(tmp_path / "nonfinite-step2.ckpt", weights_only=True)
    assert saved["global_step"] == 2
    for key, value in snap.state.items():  # the weights before the bad step
        assert same(saved["state_dict"][key], value), key
        assert key == "net.op_threshold" or torch.isfinite(value.float()).all()  # NaN: none found


def test_nan_skip_drops_the_update_and_warns(tmp_path, monkeypatch, caplog):
    _nan_on_call(monkeypatch, 3)

    class Snapshots(L.Callback):
        def __init__(self) -> None:
            self.states: list[dict[str, torch.Tensor]] = []

        def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
            self.states.append({k: v.clone() for k, v in pl_module.state_dict().items()})

    snaps = Snapshots()
    with caplog.at_level(logging.WARNING, logger="pedpnp.training.module"):
        module = fit(tmp_path, snaps, module=tiny_module("skip"), every=0)
    assert module.skipped_steps == 1
    before, after, later = snaps.states[2], snaps.states[3], snaps.states[4]
    assert all(same(before[k], after[k]) for k in before)  # the bad step changed nothing
    assert not all(same(after[k], later[k]) for k in after)  # the next one trains again
    assert any("term 'pred' = nan at global step 2" in r.message for r in caplog.records)
    assert all(torch.isfinite(p).all() for p in module.parameters())


def test_sigterm_saves_a_checkpoint_and_stops(tmp_path):
    class Term(L.Callback):
        def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
            if trainer.global_step == 1:
                os.kill(os.getpid(), signal.SIGTERM)  # Lightning's handler only sets a flag

    with pytest.raises(SIGTERMException):
        fit(tmp_path, Term(), every=0)
    saved = torch.load(tmp_path / "last.ckpt", weights_only=True)
    assert saved["global_step"] == 2  # the batch that was running finished, then it saved
    assert signal.getsignal(signal.SIGTERM) in (signal.SIG_DFL, signal.default_int_handler, None)


def test_checkpoint_writes_are_atomic(tmp_path, monkeypatch):
    io = AtomicCheckpointIO()
    path = tmp_path / "last.ckpt"
    io.save_checkpoint({"global_step": 1, "w": torch.ones(3)}, path)

    def dies_half_way(obj, fh, *args, **kwargs):
        fh.write(b"PK\x03\x04 half a checkpoint")
        raise KeyboardInterrupt  # killed mid-write

    monkeypatch.setattr(torch, "save", dies_half_way)
    with pytest.raises(KeyboardInterrupt):
        io.save_checkpoint({"global_step": 2, "w": torch.zeros(3)}, path)
    monkeypatch.undo()
    assert torch.load(path, weights_only=True)["global_step"] == 1  # the old one, whole
    assert sorted(p.name for p in tmp_path.iterdir()) == ["last.ckpt"]  # no temp file left
    # and Lightning's trainer really writes through it
    assert isinstance(trainer(tmp_path).strategy.checkpoint_io, AtomicCheckpointIO)


def test_a_checkpoint_write_that_fills_the_disk_says_so(tmp_path, monkeypatch):
    """torch's zip writer reports a short write as ``RuntimeError: ... unexpected pos``: with the
    disk full it becomes ``OSError(ENOSPC)`` naming the checkpoint; with space left it stays as
    it was (a different failure)."""
    import errno
    import shutil
    from collections import namedtuple

    io, path = AtomicCheckpointIO(), tmp_path / "last.ckpt"

    def short_write(obj, fh, *args, **kwargs):
        fh.write(b"PK\x03\x04 part")
        raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 267264")

    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(torch, "save", short_write)
    monkeypatch.setattr(shutil, "disk_usage", lambda p: usage(700_000, 700_000, 0))
    with pytest.raises(OSError) as full:
        io.save_checkpoint({"global_step": 2}, path)
    assert full.value.errno == errno.ENOSPC and full.value.filename == str(path)
    assert "0 bytes free" in str(full.value) and "unexpected pos" in str(full.value)
    monkeypatch.setattr(shutil, "disk_usage", lambda p: usage(10**12, 0, 10**11))
    with pytest.raises(RuntimeError, match="unexpected pos"):
        io.save_checkpoint({"global_step": 2}, path)

    def quota(obj, fh, *args, **kwargs):
        raise OSError(errno.EDQUOT, "Disk quota exceeded")

    monkeypatch.setattr(torch, "save", quota)
    with pytest.raises(OSError) as over:
        io.save_checkpoint({"global_step": 2}, path)
    assert over.value.errno == errno.EDQUOT and over.value.filename == str(path)
    assert list(tmp_path.iterdir()) == []  # no partial file left in any case


def test_step_seeds_differ_per_ddp_rank_and_rank_zero_keeps_the_single_process_seed():
    import numpy as np

    from pedpnp.training.callbacks import step_seed

    single = int(np.random.SeedSequence([7, 0, 1, 3]).generate_state(1)[0])
    assert step_seed(7, "train", 1, 3) == step_seed(7, "train", 1, 3, rank=0) == single
    seeds = {step_seed(7, "train", 1, 3, rank=r) for r in range(4)}
    assert len(seeds) == 4  # every rank draws its own noise
    assert step_seed(7, "val", 1, 3) != single  # stages draw apart


def test_training_order_depends_on_seed_and_epoch_only():
    a, b = EpochSampler(10, seed=3), EpochSampler(10, seed=3)
    torch.manual_seed(1)
    first = list(a)
    torch.manual_seed(2)
    assert list(b) == first and sorted(first) == list(range(10))
    a.set_epoch(1)
    second = list(a)
    assert second != first and sorted(second) == list(range(10))
    assert list(EpochSampler(10, seed=4)) != first
    a.resume_from(1, 4)  # a resumed epoch leaves out what it trained on
    assert list(a) == second[4:] and list(a) == second  # skip applies once
    a.resume_from(0, 10)  # resumed after the epoch's last batch: the next epoch
    assert list(a) == second and a.epoch == 1
    a.set_epoch(2)
    third = list(a)
    a.resume_from(1, 10)  # a checkpoint after epoch 1's validation: Lightning resumes in epoch 2
    a.set_epoch(2)
    assert list(a) == third and a.epoch == 2  # epoch 2 whole, not epoch 3 (nor 1 skipped twice)
    a.resume_from(1, 4)
    a.set_epoch(1)  # mid-epoch: Lightning resumes in the checkpoint's epoch
    assert list(a) == second[4:]


def _fit_logging_to(
    tmp_path, uri: str, *callbacks, epochs: int = 1, run_id=None, ckpt=None
) -> tuple[PnPModule, ResilientMLFlowLogger]:
    """Fit the tiny module logging every step to MLflow at ``uri`` (reopening ``run_id``,
    resuming from ``ckpt`` when given)."""
    logger = ResilientMLFlowLogger(
        experiment_name="pedpnp", tracking_uri=uri, fallback_dir=str(tmp_path / "out"),
        run_id=run_id,
    )  # fmt: skip
    logger.log_hyperparams({"seed": 0, "lr": 1e-3})
    torch.manual_seed(0)
    module, data = tiny_module(), TinyData()
    t = L.Trainer(
        max_epochs=epochs, accelerator="cpu", logger=logger, log_every_n_steps=1,
        enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
        limit_val_batches=0, plugins=[AtomicCheckpointIO()], callbacks=[StepSeeds(0), *callbacks],
    )  # fmt: skip
    t.fit(module, datamodule=data, ckpt_path=ckpt)
    return module, logger


def test_mlflow_unreachable_training_goes_on_and_metrics_can_be_imported(tmp_path, caplog):
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("")  # the store's folder is a file: sqlite cannot open the database
    with caplog.at_level(logging.WARNING, logger="pedpnp.runs.logger"):
        module, logger = _fit_logging_to(tmp_path, f"sqlite:///{blocker}/mlflow.db")
    assert module.global_step == 4 and logger.offline
    warned = [r.message for r in caplog.records if "MLflow unreachable" in r.message]
    assert len(warned) == 1 and "pedpnp-mlflow-import" in warned[0]
    entries = [json.loads(x) for x in logger.offline_log.read_text().splitlines()]
    losses = {e["step"] for e in entries if e.get("key") == "train/loss"}
    assert losses == {0, 1, 2, 3}  # every step's loss kept
    assert entries[-1] == {"kind": "status", "status": "FINISHED"}

    good = f"sqlite:///{tmp_path}/mlflow.db"  # MLflow is back: import the run
    run_id = import_offline(tmp_path / "out", tracking_uri=good)
    client = mlflow.MlflowClient(tracking_uri=good)
    run = client.get_run(run_id)
    assert run.info.status == "FINISHED" and run.data.params["seed"] == "0"
    history = client.get_metric_history(run_id, "train/loss")
    assert sorted(m.step for m in history) == [0, 1, 2, 3]


@pytest.mark.slow  # about 25 s: MLflow waits out SQLite's lock timeout
def test_mlflow_locked_training_goes_on(tmp_path):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    ensure_experiment(uri, "pedpnp", None)
    lock = sqlite3.connect(tmp_path / "mlflow.db", isolation_level=None)
    lock.execute("BEGIN EXCLUSIVE")  # another process holds the database
    try:
        module, logger = _fit_logging_to(tmp_path, uri)
    finally:
        lock.close()
    assert module.global_step == 4 and logger.offline
    steps = [json.loads(x).get("step") for x in logger.offline_log.read_text().splitlines()]
    assert {0, 1, 2, 3} <= set(steps)


class KillAfterSave(L.Callback):
    """Raise :class:`KilledError` in ``on_train_batch_end`` of global step ``at``: after
    :class:`ResumeCheckpoint` (earlier in the list) saved, before Lightning logs that step."""

    def __init__(self, at: int) -> None:
        self.at = at

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        if trainer.global_step == self.at:
            raise KilledError


@pytest.mark.parametrize("kill_at", [3, 6])
def test_kill_between_checkpoint_and_logging_loses_no_metric(tmp_path, kill_at):
    """``last.ckpt`` of step k is written before Lightning logs step k's metrics; a kill in that
    window used to lose that one point. The resumed run logs it from the checkpoint, once."""
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    ref, run = tmp_path / "ref", tmp_path / "run"
    ref_id = _fit_logging_to(ref, uri, ResumeCheckpoint(ref, 1), epochs=2)[1].run_id
    with pytest.raises(KilledError):
        _fit_logging_to(run, uri, ResumeCheckpoint(run, 1), KillAfterSave(kill_at), epochs=2)
    client = mlflow.MlflowClient(tracking_uri=uri)
    run_id = client.search_runs(
        [client.get_experiment_by_name("pedpnp").experiment_id],
        filter_string="attributes.status = 'FAILED'",
    )[0].info.run_id
    before = {m.step for m in client.get_metric_history(run_id, "train/loss")}
    assert before == set(range(kill_at - 1))  # the kill's step never reached MLflow
    last = run / "last.ckpt"
    assert torch.load(last, weights_only=True)["global_step"] == kill_at
    _fit_logging_to(run, uri, ResumeCheckpoint(run, 1), epochs=2, run_id=run_id, ckpt=str(last))
    for key in ("train/loss", "train/loss_pred", "epoch"):
        want = sorted((m.step, m.value) for m in client.get_metric_history(ref_id, key))
        got = sorted((m.step, m.value) for m in client.get_metric_history(run_id, key))
        assert [s for s, _ in want] == list(range(8))
        assert got == want, key  # every step once, with the uninterrupted run's value


def test_step_checkpoints_hold_the_full_state_and_say_nothing(tmp_path, caplog):
    """ResumeCheckpoint saves weights, optimiser and loops, and names that, so Lightning does not
    log "`weights_only` was not set" at every save (14 lines in a `make train`)."""
    caplog.set_level(logging.INFO, logger="lightning.pytorch")
    with pytest.raises(KilledError):
        fit(tmp_path, Interrupt(3))
    saved = torch.load(tmp_path / "last.ckpt", weights_only=True)
    assert saved["global_step"] == 3 and saved["optimizer_states"] and "loops" in saved
    assert "weights_only" not in caplog.text
