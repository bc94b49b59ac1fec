"""Reliability callbacks: per-step seeds, frequent atomic ``last.ckpt`` saves, SIGTERM, NaN stops.

Why each exists:

* :class:`StepSeeds` reseeds the global RNGs (torch, numpy, random) before every train, validation
  and test batch from ``(seed, stage, epoch, batch index)``. Anything random inside a step
  (scheduled-sampling draws, STGAT's noise) is then a function of where the step is in training,
  not of what ran before, so a resumed run draws exactly what an uninterrupted one draws.
* :class:`ResumeCheckpoint` writes ``last.ckpt`` every ``every_n_steps`` optimiser steps and when
  SIGTERM arrived (SLURM pre-emption): Lightning then stops after the batch and ``train`` exits with
  status :data:`SIGTERM_EXIT`. It never saves on an epoch's last batch: Lightning would resume
  such a checkpoint past that epoch's validation; the epoch-end checkpoint (written after
  validation by the best-model ``ModelCheckpoint``) covers it. It saves in ``on_train_batch_end``,
  the one place where Lightning's loop state resumes consistently, but Lightning logs that step's
  metrics only after the hook: so the checkpoint carries them, and a resumed run logs them into its
  MLflow run when the kill came before they reached it. On a :class:`NonFiniteLossError` it saves
  ``nonfinite-step<k>.ckpt``, the last good weights and optimiser state.
* :class:`AtomicCheckpointIO` makes every checkpoint write go to a temporary file that is renamed
  into place, so a kill never leaves a half-written ``last.ckpt``.

And one that is no reliability check: :class:`FigureLogger` keeps the qualitative panels of
evaluation passes and logs the validation figures to MLflow.
"""

from __future__ import annotations

import errno
import logging
import os
import random
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
from lightning.fabric.plugins.io.torch_io import TorchCheckpointIO
from lightning.fabric.utilities.apply_func import convert_tensors_to_scalars

from pedpnp.core.checkpoint_file import load_checkpoint, seal
from pedpnp.core.geometry import BEVGrid, world_to_actor
from pedpnp.core.io import atomic_write
from pedpnp.metrics.bootstrap import SceneStates

log = logging.getLogger(__name__)

#: ``python -m pedpnp.train`` exit status after SIGTERM (128 + 15, the shell's convention): a
#: checkpoint was written and ``resume=true`` continues the run.
SIGTERM_EXIT = 143
_STAGES = {"train": 0, "val": 1, "test": 2}


class NonFiniteLossError(RuntimeError):
    """A loss term or network output was NaN or infinite (``nan_policy=stop``, or ``skip`` when
    the weights cannot recover); the message names term and step. ``weights_ok`` is False when
    the weights before that step already give NaN/Inf outputs (or are NaN/Inf themselves)."""

    def __init__(self, message: str, global_step: int, weights_ok: bool = True) -> None:
        super().__init__(message)
        self.global_step = global_step
        self.weights_ok = weights_ok


def step_seed(seed: int, stage: str, epoch: int, batch_idx: int, rank: int = 0) -> int:
    """A 32-bit seed that depends only on ``(seed, stage, epoch, batch_idx, rank)``. DDP ranks see
    different frames at the same batch index, so each draws its own noise; rank 0 (and a single
    process) keeps the seed of ``(seed, stage, epoch, batch_idx)`` alone."""
    entropy = [int(seed) & 0xFFFFFFFF, _STAGES[stage], int(epoch), int(batch_idx)]
    seq = np.random.SeedSequence(entropy + ([int(rank)] if rank else []))
    return int(seq.generate_state(1)[0])


def seed_all(value: int) -> None:
    """Seed torch (every device), numpy and ``random`` with ``value``."""
    torch.manual_seed(value)
    np.random.seed(value)
    random.seed(value)


class StepSeeds(L.Callback):
    """Reseed the global RNGs before each batch from ``(seed, stage, epoch, batch_idx, rank)``."""

    def __init__(self, seed: int) -> None:
        self.seed = int(seed)

    def on_train_batch_start(
        self, trainer: L.Trainer, pl_module: Any, batch: Any, batch_idx: int
    ) -> None:
        seed_all(
            step_seed(self.seed, "train", trainer.current_epoch, batch_idx, trainer.global_rank)
        )

    def on_validation_batch_start(
        self,
        trainer: L.Trainer,
        pl_module: Any,
        batch: Any,
        batch_idx: int,
        dataloader_idx: int = 0,
    ) -> None:
        seed_all(step_seed(self.seed, "val", trainer.current_epoch, batch_idx, trainer.global_rank))

    def on_test_batch_start(
        self,
        trainer: L.Trainer,
        pl_module: Any,
        batch: Any,
        batch_idx: int,
        dataloader_idx: int = 0,
    ) -> None:
        seed_all(step_seed(self.seed, "test", 0, batch_idx, trainer.global_rank))


def _save_full_state(trainer: L.Trainer, path: Path) -> None:
    """Write a resumable checkpoint (weights, optimiser, loops, callbacks) to ``path``. This is a
    write, not a read (reads go through :func:`pedpnp.core.checkpoint_file.load_checkpoint`);
    naming the full state keeps Lightning from logging that it defaulted to it at every save."""
    trainer.save_checkpoint(path, weights_only=False)


class ResumeCheckpoint(L.Callback):
    """``dirpath/last.ckpt`` every ``every_n_steps`` optimiser steps (0: never) and on SIGTERM;
    ``dirpath/nonfinite-step<k>.ckpt`` when a :class:`NonFiniteLossError` stops the run."""

    def __init__(self, dirpath: str | os.PathLike[str], every_n_steps: int) -> None:
        if every_n_steps < 0:
            raise ValueError(
                f"ckpt_every_n_steps must be >= 0 (0: epoch ends only), got {every_n_steps}"
            )
        self.dirpath, self.every_n_steps = Path(dirpath), int(every_n_steps)
        self._saved_at = -1
        self.sigterm_saved = False
        self._pending: dict[str, Any] | None = None  # the saving step's metrics, not yet logged
        self.restored_pending: dict[str, Any] | None = None

    @property
    def last_path(self) -> Path:
        return self.dirpath / "last.ckpt"

    def on_train_batch_end(
        self, trainer: L.Trainer, pl_module: Any, outputs: Any, batch: Any, batch_idx: int
    ) -> None:
        if batch_idx + 1 >= trainer.num_training_batches:
            return  # the epoch-end checkpoint, after validation, covers this batch
        step = trainer.global_step
        due = self.every_n_steps > 0 and step % self.every_n_steps == 0
        if (trainer.received_sigterm or due) and step != self._saved_at:
            self._pending = _unlogged_step_metrics(trainer)
            try:
                _save_full_state(trainer, self.last_path)
            finally:
                self._pending = None
            self._saved_at = step
            if trainer.received_sigterm:
                self.sigterm_saved = True
                log.warning("SIGTERM: saved %s at global step %d", self.last_path, step)

    def state_dict(self) -> dict[str, Any]:
        return {"pending_log": self._pending}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.restored_pending = state_dict.get("pending_log")

    def on_train_start(self, trainer: L.Trainer, pl_module: Any) -> None:
        """Resumed from a checkpoint of this callback: log the checkpointed step's metrics into
        every logger that can tell it lacks them (``log_missing_metrics``, the MLflow logger)."""
        pending, self.restored_pending = self.restored_pending, None
        if not pending:
            return
        for logger in trainer.loggers:
            fill = getattr(logger, "log_missing_metrics", None)
            if fill is not None:
                filled = fill(pending["metrics"], pending["step"])
                if filled:
                    log.info("resume: logged step %d's %s", pending["step"], sorted(filled))

    def on_exception(self, trainer: L.Trainer, pl_module: Any, exception: BaseException) -> None:
        if isinstance(exception, NonFiniteLossError):
            path = self.dirpath / f"nonfinite-step{exception.global_step}.ckpt"
            _save_full_state(trainer, path)
            log.error(
                "%s (before global step %d) saved to %s",
                "last good state" if exception.weights_ok else "state",
                exception.global_step,
                path,
            )


def _unlogged_step_metrics(trainer: L.Trainer) -> dict[str, Any] | None:
    """``{"step", "metrics"}``: what Lightning's logger connector logs for the current training
    batch right after ``on_train_batch_end`` (the same test, values and step as
    ``update_train_step_metrics``), or ``None`` when it logs nothing for this batch."""
    connector = trainer._logger_connector
    if trainer.fit_loop._should_accumulate() or not trainer.loggers:
        return None
    if not (connector.should_update_logs or trainer.fast_dev_run):
        return None
    metrics = dict(convert_tensors_to_scalars(connector.metrics["log"]))
    if not metrics:
        return None
    step = metrics.pop("step", None)
    if step is None:
        metrics.setdefault("epoch", trainer.current_epoch)
        step = trainer.fit_loop.epoch_loop._batches_that_stepped
    return {"step": int(step), "metrics": metrics}


class AtomicCheckpointIO(TorchCheckpointIO):
    """Checkpoint files that are whole, sealed and read safely.

    Writes: ``torch.save`` to a temporary file beside the target, fsync, then ``os.replace``
    (:func:`pedpnp.core.io.atomic_write`): a kill leaves the previous checkpoint or the new one,
    never part of one; every checkpoint carries its content hash
    (:func:`pedpnp.core.checkpoint_file.seal`). Remote paths (``s3://``...) fall back to
    Lightning's own writer (sealed too). Reads (resume, ``test(ckpt_path="best")``):
    :func:`pedpnp.core.checkpoint_file.load_checkpoint`, weights only and the hash verified."""

    def load_checkpoint(
        self, path: str | os.PathLike[str], map_location: Any = None, weights_only: Any = None
    ) -> dict[str, Any]:
        if "://" in str(path):
            return super().load_checkpoint(path, map_location=map_location, weights_only=True)
        return load_checkpoint(path, map_location=map_location or "cpu")

    def save_checkpoint(
        self, checkpoint: dict[str, Any], path: str | os.PathLike[str], storage_options: Any = None
    ) -> None:
        seal(checkpoint)
        if "://" in str(path):
            super().save_checkpoint(checkpoint, path, storage_options)
            return

        def write(tmp: Path) -> None:
            try:
                with open(tmp, "wb") as fh:
                    torch.save(checkpoint, fh)
                    fh.flush()
                    os.fsync(fh.fileno())
            except (RuntimeError, OSError) as err:
                mapped = disk_full_error(err, tmp, path)
                if mapped is err:
                    raise
                raise mapped from err

        atomic_write(path, write)


#: Free bytes below which a failed write counts as a full disk (:func:`disk_full_error`).
DISK_FULL_BYTES = 1 << 20
#: The ``OSError`` numbers of a full disk, a quota or a file-size limit (``EFBIG``: ``ulimit -f``
#: or the file system's largest file); ``pedpnp.train`` says "disk full" / "file too large".
DISK_FULL_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG)


def disk_full_error(err: BaseException, tmp: Path, path: str | os.PathLike[str]) -> BaseException:
    """``err`` of a failed checkpoint write, as ``OSError(ENOSPC)`` naming ``path`` when the disk is
    full: torch's zip writer reports a short write as ``RuntimeError: ... unexpected pos``, which
    says nothing of the cause. Judged while the partial ``tmp`` still takes its space: less than
    :data:`DISK_FULL_BYTES` free (or an ``OSError`` that already says ENOSPC / EDQUOT)."""
    import shutil

    if isinstance(err, OSError) and err.errno in DISK_FULL_ERRNOS:
        return OSError(err.errno, os.strerror(err.errno), str(path))
    try:
        free = shutil.disk_usage(tmp.parent).free
    except OSError:
        return err
    if free >= DISK_FULL_BYTES:
        return err
    return OSError(
        errno.ENOSPC,
        f"{os.strerror(errno.ENOSPC)} ({free} bytes free; {type(err).__name__}: "
        f"{' '.join(str(err).split())[:120]})",
        str(path),
    )


def _panel_title(meta: dict[str, Any], frame: int) -> str:
    """``"simtown scene 200000, t0 = 3.0 s"`` from a frame's ``meta`` (whatever keys it has)."""
    parts = [
        str(meta.get("dataset", "")),
        f"scene {meta['scene_id']}" if "scene_id" in meta else "",
    ]
    if "t0" in meta:
        parts.append(f"t0 = {meta['t0']:g} s")
    return ", ".join(p for p in parts if p) or f"frame {frame}"


class FigureLogger(L.Callback):
    """Keeps the qualitative BEV panels of evaluation passes and renders validation figures into
    MLflow (:func:`pedpnp.viz.plots.evaluation_figures`).

    Panels are CPU copies of the first ``num_panels`` frames of a pass (inputs, truths, kept
    detections, forecasts, from what ``validation_step`` / ``test_step`` return), kept on rank 0
    for every test pass when ``test`` is set and for the validation epochs that render figures
    (``every_n_epochs``: N > 0 every N epochs, 0 the last epoch only, < 0 never). After such an
    epoch the figures of ``pl_module.results["val"]`` and the panels go to the trainer's first
    :class:`~lightning.pytorch.loggers.MLFlowLogger` as ``figures/val/epoch<k>/<name>.png``.
    ``None`` settings are the module's ``metrics`` config (``figures_every_n_epochs``,
    ``num_panels``). The last pass's panels of each stage are in :attr:`panels`.
    """

    def __init__(
        self, every_n_epochs: int | None = None, num_panels: int | None = None, test: bool = False
    ) -> None:
        self.every_n_epochs, self.num_panels, self.test = every_n_epochs, num_panels, test
        self.panels: dict[str, list[dict[str, Any]]] = {"val": [], "test": []}
        self._collect = {"val": False, "test": False}

    def _wants(self, trainer: L.Trainer, pl_module: Any, stage: str) -> bool:
        if not trainer.is_global_zero:  # only rank 0 draws figures
            return False
        if stage == "test":
            return self.test
        n = self.every_n_epochs
        n = int(pl_module.metric_cfg["figures_every_n_epochs"]) if n is None else n
        if n < 0 or trainer.sanity_checking:
            return False
        epoch = trainer.current_epoch
        if n == 0:
            return trainer.max_epochs is not None and epoch == trainer.max_epochs - 1
        return (epoch + 1) % n == 0

    def _start(self, trainer: L.Trainer, pl_module: Any, stage: str) -> None:
        self._collect[stage] = self._wants(trainer, pl_module, stage)
        self.panels[stage] = []

    def on_validation_epoch_start(self, trainer: L.Trainer, pl_module: Any) -> None:
        self._start(trainer, pl_module, "val")

    def on_test_epoch_start(self, trainer: L.Trainer, pl_module: Any) -> None:
        self._start(trainer, pl_module, "test")

    def on_validation_batch_end(
        self,
        trainer: L.Trainer,
        pl_module: Any,
        outputs: Any,
        batch: Any,
        batch_idx: int,
        dataloader_idx: int = 0,
    ) -> None:
        if self._collect["val"]:
            self.keep("val", pl_module, batch, outputs)

    def on_test_batch_end(
        self,
        trainer: L.Trainer,
        pl_module: Any,
        outputs: Any,
        batch: Any,
        batch_idx: int,
        dataloader_idx: int = 0,
    ) -> None:
        if self._collect["test"]:
            self.keep("test", pl_module, batch, outputs)

    def keep(self, stage: str, pl_module: Any, batch: Any, out: dict[str, Any]) -> None:
        """Keep CPU copies of ``batch``'s frames while fewer than ``num_panels`` are kept; ``out``
        is what the module's evaluation step returned for it."""
        panels = self.panels[stage]
        limit = self.num_panels
        limit = int(pl_module.metric_cfg["num_panels"]) if limit is None else limit
        det = out["detections"]
        for f in range(batch.num_frames):
            if len(panels) >= limit:
                return
            gt, dsel = batch.batch_idx == f, det.batch_idx == f
            panels.append(
                {
                    "lidar": batch.lidar[f].amax(0).float().cpu().numpy(),
                    "map": batch.map[f].float().cpu().numpy(),
                    "gt_boxes": batch.gt_boxes[gt].cpu().numpy(),
                    "gt_future": batch.gt_future[gt].cpu().numpy(),
                    "gt_future_valid": batch.gt_future_valid[gt].cpu().numpy(),
                    "missed": out["missed"][gt].cpu().numpy(),
                    "det_boxes": det.boxes[dsel].detach().cpu().numpy(),
                    "det_scores": det.scores[dsel].detach().cpu().numpy(),
                    "pmf": out["pmf"][dsel].detach().float().cpu().numpy(),
                    "scene": out["scene"][f].detach().float().cpu().numpy(),
                    "agg": out["agg"][f].detach().float().cpu().numpy(),
                    "occupancy": batch.occupancy[f].float().cpu().numpy(),
                    "input_grid": pl_module.input_grid,
                    "scene_grid": pl_module.scene_grid,
                    "actor_grid": pl_module.actor_grid,
                    "title": _panel_title(batch.meta[f] if batch.meta else {}, f),
                }
            )

    def result(self, pl_module: Any, stage: str) -> dict[str, Any]:
        """``pl_module.results[stage]`` with this pass's panels: what the figures draw."""
        return {**pl_module.results[stage], "panels": self.panels[stage]}

    def on_validation_end(self, trainer: L.Trainer, pl_module: Any) -> None:
        """After the module's epoch end (its results are there): the figures into MLflow."""
        if not (self._collect["val"] and self.panels["val"]):
            return
        from lightning.pytorch.loggers import MLFlowLogger

        loggers = [lg for lg in trainer.loggers if isinstance(lg, MLFlowLogger)]
        if not loggers:
            return
        import matplotlib.pyplot as plt

        from pedpnp.viz.plots import evaluation_figures

        dt = pl_module.metric_cfg.get("dt")
        for name, fig in evaluation_figures(self.result(pl_module, "val"), dt=dt).items():
            path = f"figures/val/epoch{trainer.current_epoch:03d}/{name}.png"
            try:
                loggers[0].experiment.log_figure(loggers[0].run_id, fig, path)
            except Exception as err:
                log.warning("figure %s not logged: %s: %s", path, type(err).__name__, err)
            finally:
                plt.close(fig)


def off_grid_share(
    boxes: np.ndarray, future: np.ndarray, valid: np.ndarray, actor_grid: BEVGrid
) -> tuple[float, float, int]:
    """Share of valid (actor, step) future targets outside ``actor_grid``, all steps and the last.

    ``boxes (N, 5)`` (x, y, heading, ...), ``future (N, T, 2)`` ego-frame centroids, ``valid
    (N, T)``; the targets are taken into each actor's frame (``core.geometry.world_to_actor``) as
    the head sees them. Returns ``(share, share at the last step, valid pairs)``; NaN without pairs.
    """
    if len(boxes) == 0 or not valid.any():
        return float("nan"), float("nan"), 0
    poses = torch.from_numpy(np.asarray(boxes[:, :3], np.float64))
    loc = world_to_actor(poses, torch.from_numpy(np.asarray(future, np.float64))).numpy()
    off = ~actor_grid.contains(loc) & valid
    last = valid[:, -1]
    final = float(off[:, -1].sum() / last.sum()) if last.any() else float("nan")
    return float(off.sum() / valid.sum()), final, int(valid.sum())


class SceneStateRecorder(L.Callback):
    """Records, per test scene, what each test batch added to the module's test metrics: the
    input of the bootstrap over scenes (:class:`pedpnp.metrics.bootstrap.SceneStates`, in
    :attr:`states` after the test). Needs the scene-aligned test batches a single-process
    :class:`~pedpnp.data.datamodule.CachedDataModule` makes (``eval_batches["test"]``)."""

    def __init__(self, datamodule: Any) -> None:
        self.datamodule = datamodule
        self.states: SceneStates | None = None

    def on_test_epoch_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self.states = SceneStates(pl_module.metrics["test"])

    def on_test_batch_end(
        self,
        trainer: L.Trainer,
        pl_module: L.LightningModule,
        outputs: Any,
        batch: Any,
        batch_idx: int,
        dataloader_idx: int = 0,
    ) -> None:
        batches = getattr(self.datamodule, "eval_batches", {}).get("test")
        if batches is None or self.states is None:
            raise RuntimeError(
                "bootstrap: the test loader holds no scene-aligned batches (a single-process "
                "CachedDataModule makes them); set bootstrap.replicates=0 to evaluate without"
            )
        self.states.record(batches.batch_scenes[batch_idx])


class ActorGridCheck(L.Callback):
    """At fit start: how many training targets the actor grid holds.

    The motion head forecasts over ``actor_grid`` only; targets outside it are scored on its border
    (docs/metrics.md), so a grid too small for the data's horizon makes every motion number say
    less. Logs the share of the training split's (actor, step) targets off the grid, warns above
    ``max_share``, and logs ``data/targets_off_actor_grid`` (+ ``_final``) to the run.
    """

    def __init__(self, max_share: float = 0.01) -> None:
        self.max_share = max_share

    def on_fit_start(self, trainer: L.Trainer, pl_module: Any) -> None:
        data = getattr(trainer, "datamodule", None)
        dataset = getattr(data, "datasets", {}).get("train") if data is not None else None
        frames = getattr(dataset, "frames", None)
        if not frames:
            return
        boxes = np.concatenate([f.gt_boxes for f in frames])
        future = np.concatenate([f.gt_future for f in frames])
        valid = np.concatenate([f.gt_future_valid for f in frames]).astype(bool)
        share, final, pairs = off_grid_share(boxes, future, valid, pl_module.actor_grid)
        if pairs == 0:
            return
        g = pl_module.actor_grid
        text = (
            f"actor grid x [{g.x_min:g}, {g.x_max:g}) y [{g.y_min:g}, {g.y_max:g}) m: "
            f"{share:.2%} of {pairs} training (actor, step) targets lie off it ({final:.2%} at the "
            "last step)"
        )
        if share > self.max_share:
            log.warning(
                "%s; more than %.0f%%: set actor_grid.height/width/resolution/offset_x so that it "
                "holds the horizon",
                text,
                100 * self.max_share,
            )
        else:
            log.info(text)
        if trainer.logger is not None and trainer.is_global_zero:
            trainer.logger.log_metrics(
                {"data/targets_off_actor_grid": share, "data/targets_off_actor_grid_final": final},
                step=0,
            )
