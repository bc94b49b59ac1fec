"""Which boxes the prediction head trains on: ground truth, detections, or a schedule between them.

The paper's scheduled sampling draws, per frame, ground-truth boxes with probability ``gt_share``:
1.0 for the first ``warmup_steps`` iterations, then ``drop`` less every ``step_every`` iterations,
down to ``floor``. ``gt_only`` keeps 1.0; ``none`` uses detections from the start (0.0).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass(frozen=True)
class Curriculum:
    """``gt_share(step)`` and a per-frame draw. Paper: warmup 10k, then -0.1 every 5k, floor 0."""

    warmup_steps: int = 10_000
    step_every: int = 5_000
    drop: float = 0.1
    floor: float = 0.0
    start: float = 1.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.floor <= self.start <= 1.0:
            raise ValueError(
                f"curriculum: need 0 <= floor ({self.floor}) <= start ({self.start}) <= 1"
            )
        if self.warmup_steps < 0 or self.step_every < 1 or self.drop < 0:
            raise ValueError(
                "curriculum: warmup_steps >= 0, step_every >= 1 and drop >= 0 are required, got "
                f"{self.warmup_steps}, {self.step_every}, {self.drop}"
            )

    def gt_share(self, step: int) -> float:
        """Probability that a frame at global ``step`` trains on ground-truth boxes."""
        if step < self.warmup_steps:
            return self.start
        drops = (step - self.warmup_steps) // self.step_every + 1
        return max(self.floor, self.start - drops * self.drop)

    def draw(self, step: int, num_frames: int, generator: torch.Generator | None = None) -> Tensor:
        """``(B,)`` bool: True where the frame uses ground-truth boxes at this step."""
        share = self.gt_share(step)
        if share >= 1.0:
            return torch.ones(num_frames, dtype=torch.bool)
        if share <= 0.0:
            return torch.zeros(num_frames, dtype=torch.bool)
        return torch.rand(num_frames, generator=generator) < share
