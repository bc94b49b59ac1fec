"""A bootstrap over test scenes of every metric: per-scene metric states, resampled and merged.

Frames of one scene share a town, its pedestrians and its parked cars, so they are not
independent draws; the scene is the unit the test split samples. One evaluation pass records
what each scene added to every torchmetrics state (:class:`SceneStates`); a bootstrap replicate
draws scenes with replacement (:func:`resample_counts`), merges their states (``sum`` states
weighted by the draw counts, ``cat`` states repeated) and computes the metrics as the full pass
does. Replicate ``b`` is the same draw for every run that evaluated the same scenes with the same
``seed``, so replicates pair across models and training seeds.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn
from torchmetrics import Metric
from torchmetrics.utilities.data import dim_zero_cat, dim_zero_sum
from tqdm.auto import tqdm


def _metrics(module: nn.Module) -> list[tuple[str, Metric]]:
    """The torchmetrics of ``module`` (itself included) by qualified name; a state whose
    reduction is neither ``sum`` nor ``cat`` is refused (its merge is not a sum of scenes)."""
    found = [(n, m) for n, m in module.named_modules() if isinstance(m, Metric)]
    for name, metric in found:
        for state, fx in metric._reductions.items():
            if fx not in (dim_zero_sum, dim_zero_cat):
                raise ValueError(
                    f"bootstrap: {name or type(metric).__name__}.{state} reduces with {fx}; "
                    "allowed: sum or cat states"
                )
    return found


def resample_counts(num_scenes: int, replicates: int, seed: int) -> np.ndarray:
    """``(replicates, num_scenes)`` int64 draw counts: row ``b`` says how often each scene is in
    replicate ``b`` (each row sums to ``num_scenes``). Depends on the three arguments only."""
    if num_scenes < 1 or replicates < 1:
        raise ValueError(
            f"bootstrap: needs scenes and replicates >= 1, got {num_scenes}, {replicates}"
        )
    rng = np.random.default_rng(seed)
    return rng.multinomial(num_scenes, np.full(num_scenes, 1.0 / num_scenes), size=replicates)


class SceneStates:
    """What one pass added to every state of the metrics in ``module``, per scene.

    Call :meth:`record` after each batch with the scene the batch came from (a batch holds the
    frames of one scene: :class:`pedpnp.data.datamodule.SceneBatchSampler`); batches of one scene
    add up. :meth:`load` then puts the metrics in the state a pass over a multiset of scenes
    would have left.
    """

    def __init__(self, module: nn.Module) -> None:
        self.module = module
        self.metrics = _metrics(module)
        self.scenes: dict[int, dict[str, dict[str, Any]]] = {}
        self._mark = self._marks()
        self._stacked: dict[str, dict[str, Tensor]] | None = None

    def _marks(self) -> dict[str, dict[str, Any]]:
        """The current states: a clone of each ``sum`` tensor, the length of each ``cat`` list."""
        marks: dict[str, dict[str, Any]] = {}
        for name, metric in self.metrics:
            marks[name] = {}
            for state in metric._defaults:
                value = getattr(metric, state)
                marks[name][state] = len(value) if isinstance(value, list) else value.clone()
        return marks

    def record(self, scene: int) -> None:
        """Add what the metrics gained since the last call to ``scene``'s states."""
        mine = self.scenes.setdefault(int(scene), {})
        now = self._marks()
        for name, metric in self.metrics:
            held = mine.setdefault(name, {})
            for state in metric._defaults:
                value, before = getattr(metric, state), self._mark[name][state]
                if isinstance(value, list):
                    held.setdefault(state, []).extend(t.detach().clone() for t in value[before:])
                else:
                    delta = value.detach() - before
                    held[state] = held[state] + delta if state in held else delta
        self._mark = now
        self._stacked = None

    @property
    def scene_ids(self) -> list[int]:
        """The recorded scenes, in the order :meth:`load`'s counts refer to."""
        return sorted(self.scenes)

    def _stack(self) -> dict[str, dict[str, Tensor]]:
        if self._stacked is None:
            ids = self.scene_ids
            self._stacked = {
                name: {
                    state: torch.stack([self.scenes[s][name][state] for s in ids])
                    for state in metric._defaults
                    if not isinstance(getattr(metric, state), list)
                }
                for name, metric in self.metrics
            }
        return self._stacked

    def load(self, counts: Sequence[int] | np.ndarray) -> None:
        """Reset the metrics and set every state to the merge of scene ``scene_ids[i]`` taken
        ``counts[i]`` times (all ones: the recorded pass itself)."""
        ids = self.scene_ids
        if len(counts) != len(ids):
            raise ValueError(f"bootstrap: {len(counts)} counts for {len(ids)} scenes")
        stacked = self._stack()
        for name, metric in self.metrics:
            metric.reset()
            merged: dict[str, Any] = {}
            for state in metric._defaults:
                if state in stacked[name]:
                    x = stacked[name][state]
                    w = torch.as_tensor(np.asarray(counts), dtype=x.dtype, device=x.device)
                    merged[state] = (w.view(-1, *([1] * (x.dim() - 1))) * x).sum(0)
                else:
                    merged[state] = [
                        t
                        for s, c in zip(ids, counts, strict=True)
                        for _ in range(int(c))
                        for t in self.scenes[s][name].get(state, [])
                    ]
            metric.merge_state(merged)
            metric._update_count = 1  # merged states count as an update: compute() warns at 0

    def replicates(
        self,
        compute: Callable[[], dict[str, float]],
        keys: Iterable[str],
        num: int,
        seed: int,
        progress: bool = False,
    ) -> np.ndarray:
        """``(num, len(keys))`` float64: ``compute()``'s ``keys`` on ``num`` scene resamples
        (:func:`resample_counts` with ``seed``); the metrics are left holding the full pass."""
        keys = list(keys)
        counts = resample_counts(len(self.scenes), num, seed)
        out = np.empty((num, len(keys)), dtype=np.float64)
        try:
            for b in tqdm(range(num), desc="bootstrap", unit="draw", disable=not progress):
                self.load(counts[b])
                values = compute()
                out[b] = [values[k] for k in keys]
        finally:
            self.load(np.ones(len(self.scenes), dtype=np.int64))
        return out
