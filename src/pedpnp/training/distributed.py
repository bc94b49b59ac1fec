"""Multi-process training helpers: a ``ddp_spawn`` strategy that brings rank 0's results home.

Lightning's spawn launcher runs ``fit``/``test`` in child processes and hands back to the main
process only the weights, ``best_model_path`` and ``callback_metrics``. ``pedpnp.train`` also reads,
after ``fit`` and ``test``, the checkpoint callback's ``best_model_score`` and ``last_model_path``
(the returned metric, ``model.ckpt``) and the module's ``results`` (``metrics.json``).
:class:`SpawnDDPStrategy` carries those back too, so ``trainer=ddp_spawn`` writes the same outputs
as a single-process run, and gives each rank its own metric states (see :meth:`setup`).
"""

from __future__ import annotations

import os
import tempfile
from typing import Any

import lightning as L
import torch
from lightning.pytorch.callbacks import ModelCheckpoint
from lightning.pytorch.strategies import DDPStrategy
from lightning.pytorch.strategies.launchers.multiprocessing import _MultiProcessingLauncher
from torchmetrics import Metric

from pedpnp.core.checkpoint_file import load_checkpoint, seal

_KEY = "pedpnp"
_CKPT_FIELDS = ("best_model_score", "best_model_path", "last_model_path", "best_k_models")


class _ResultsLauncher(_MultiProcessingLauncher):
    """The spawn launcher, also returning the module's ``results`` and the checkpoint state."""

    def get_extra_results(self, trainer: L.Trainer) -> dict[str, Any]:
        state = super().get_extra_results(trainer)  # Lightning's callback_metrics
        state["results"] = getattr(trainer.lightning_module, "results", None)
        ckpt = trainer.checkpoint_callback
        if isinstance(ckpt, ModelCheckpoint):
            state["checkpoint"] = {k: getattr(ckpt, k) for k in _CKPT_FIELDS}
        # Through a file, as Lightning does with the weights: the result pipe is read only after
        # every worker exited, so a message over the pipe's buffer (64 kB) would block rank 0.
        fd, path = tempfile.mkstemp(suffix=".pt", prefix="pedpnp-results-")
        os.close(fd)
        torch.save(seal(state), path)
        return {_KEY: path}

    def update_main_process_results(self, trainer: L.Trainer, extra: dict[str, Any]) -> None:
        state = load_checkpoint(extra[_KEY])  # weights only: the file lies in a shared /tmp
        os.remove(extra[_KEY])
        super().update_main_process_results(trainer, state)
        if state.get("results") is not None:
            trainer.lightning_module.results = state["results"]
        ckpt = trainer.checkpoint_callback
        if isinstance(ckpt, ModelCheckpoint) and "checkpoint" in state:
            for key, value in state["checkpoint"].items():
                setattr(ckpt, key, value)


class SpawnDDPStrategy(DDPStrategy):
    """``DDPStrategy(start_method="spawn")`` whose launcher returns pedpnp's results (see module
    docstring). Takes :class:`~lightning.pytorch.strategies.DDPStrategy`'s keyword arguments."""

    def __init__(self, **kwargs: Any) -> None:
        if kwargs.pop("start_method", "spawn") != "spawn":
            raise ValueError("SpawnDDPStrategy: start_method must be 'spawn'")
        super().__init__(start_method="spawn", **kwargs)

    def _configure_launcher(self) -> None:
        self._launcher = _ResultsLauncher(self, start_method="spawn")

    def setup(self, trainer: L.Trainer) -> None:
        # Spawned CPU ranks get the module through shared memory. Lightning un-shares parameters
        # and buffers, not torchmetrics states (plain tensor attributes): every rank's in-place
        # `+=` would land in one tensor and the reduced sums would count each frame twice.
        for module in self.lightning_module.modules():
            if isinstance(module, Metric):
                module.reset()  # fresh, private copies of the default states
        super().setup(trainer)
