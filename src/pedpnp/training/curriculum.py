"""Which boxes the prediction head trains on: ground truth, detections, or a schedule between them.

The paper's scheduled sampling draws, per frame, ground-truth boxes with probability ``gt_share``:
1.0 for the first ``warmup_steps`` iterations, then ``drop`` less every ``step_every`` iterations,
down to ``floor``; after that the model is "trained to convergence ... by using only detections".
``gt_only`` keeps 1.0; ``none`` uses detections from the start (0.0).

``fit_fraction`` scales the schedule to the run: with it set, :meth:`Curriculum.fitted` replaces the
lengths so that the share reaches ``floor`` at that fraction of the run's optimiser steps, keeping the
paper's proportions (warm-up = 2 x ``step_every``; 10k / 5k there). ``gt_boxes`` says which labelled
pedestrians a ground-truth frame feeds the head: ``all`` (those without LiDAR points too) or
``detectable`` (at least ``detection.min_points`` points: the ones a detector can find).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch
from torch import Tensor

GT_BOXES = ("detectable", "all")


@dataclass(frozen=True)
class Curriculum:
    """``gt_share(step)`` and a per-frame draw. Paper: warmup 10k, then -0.1 every 5k, floor 0."""

    warmup_steps: int = 10_000
    step_every: int = 5_000
    drop: float = 0.1
    floor: float = 0.0
    start: float = 1.0
    fit_fraction: float | None = None
    gt_boxes: str = "detectable"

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
        if self.fit_fraction is not None and not 0.0 < self.fit_fraction <= 1.0:
            raise ValueError(
                f"curriculum.fit_fraction = {self.fit_fraction}: must lie in (0, 1] or be null"
            )
        if self.gt_boxes not in GT_BOXES:
            raise ValueError(
                f"curriculum.gt_boxes = {self.gt_boxes!r}: allowed: {', '.join(GT_BOXES)}"
            )

    @property
    def floor_step(self) -> float:
        """The first step at which ``gt_share`` equals ``floor`` (0 when it starts there; inf
        when it never gets there)."""
        if self.start <= self.floor:
            return 0
        if self.drop <= 0:
            return math.inf
        drops = math.ceil((self.start - self.floor) / self.drop - 1e-9)
        return self.warmup_steps + (drops - 1) * self.step_every

    def fitted(self, total_steps: int) -> Curriculum:
        """This schedule with lengths fitted to a run of ``total_steps`` (see the module docstring);
        itself when ``fit_fraction`` is None or the share never changes."""
        if self.fit_fraction is None or self.start <= self.floor or self.drop <= 0:
            return self
        drops = math.ceil((self.start - self.floor) / self.drop - 1e-9)
        target = self.fit_fraction * max(int(total_steps), 1)  # floor_step = 2e + (drops-1) e
        every = max(1, int(target / (drops + 1)))
        return dataclasses.replace(self, warmup_steps=2 * every, step_every=every)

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
