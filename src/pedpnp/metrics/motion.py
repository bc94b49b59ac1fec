"""Actor-motion negative log likelihood per future step."""

from __future__ import annotations

import torch
from torch import Tensor
from torchmetrics import Metric


class MotionNLL(Metric):
    """Mean NLL of the ground-truth cell over matched true positives, per step and overall.

    States (all ``sum`` reduce): ``nll_sum`` ``(T,)`` float64, ``step_count`` ``(T,)`` long (valid
    (actor, step) pairs), ``actor_count`` () long (actors with at least one valid step).

    ``compute()`` returns ``{"nll": mean over all valid (actor, step) pairs, "nll_final": mean over
    valid actors at the last step, "nll_per_step": (T,), "count": number of actors}``. A mean over
    no pairs is NaN (never 0, which would look like a perfect forecast); ``count`` is then 0.
    Entries where ``valid`` is False are never read (NaN / inf there are harmless).
    """

    is_differentiable = False
    higher_is_better = False
    full_state_update = False

    nll_sum: Tensor
    step_count: Tensor
    actor_count: Tensor

    def __init__(self, num_steps: int, **kwargs) -> None:
        super().__init__(**kwargs)
        if num_steps < 1:
            raise ValueError("MotionNLL: num_steps must be positive")
        self.num_steps = int(num_steps)
        T = self.num_steps
        self.add_state("nll_sum", default=torch.zeros(T, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("step_count", default=torch.zeros(T, dtype=torch.long), dist_reduce_fx="sum")
        self.add_state(
            "actor_count", default=torch.zeros((), dtype=torch.long), dist_reduce_fx="sum"
        )

    def update(self, nll: Tensor, valid: Tensor | None = None) -> None:
        """Add ``nll`` ``(M, T)`` per-step NLLs with ``valid`` ``(M, T)`` bool (None: all valid)."""
        if nll.ndim != 2 or nll.shape[1] != self.num_steps:
            raise ValueError(
                f"MotionNLL: nll must be (M, {self.num_steps}), got {tuple(nll.shape)}"
            )
        dev = self.nll_sum.device
        nll = nll.detach().to(dev, torch.float64)
        valid = torch.ones_like(nll, dtype=torch.bool) if valid is None else valid.to(dev).bool()
        if valid.shape != nll.shape:
            raise ValueError(f"MotionNLL: valid {tuple(valid.shape)} != nll {tuple(nll.shape)}")
        self.nll_sum += torch.where(valid, nll, torch.zeros_like(nll)).sum(0)
        self.step_count += valid.sum(0)
        self.actor_count += valid.any(1).sum()

    def compute(self) -> dict[str, Tensor]:
        """See the class docstring; float64 means, NaN where nothing was counted."""
        nan = torch.full_like(self.nll_sum, float("nan"))
        per_step = torch.where(
            self.step_count > 0, self.nll_sum / self.step_count.clamp_min(1), nan
        )
        total = self.step_count.sum()
        mean = self.nll_sum.sum() / total if total > 0 else nan[0]
        return {
            "nll": mean,
            "nll_final": per_step[-1],
            "nll_per_step": per_step,
            "count": self.actor_count.clone(),
        }
