"""The share of training targets off the actor grid, against a hand-made rotation."""

from __future__ import annotations

import logging
import math
from types import SimpleNamespace

import numpy as np
import pytest

from pedpnp.core.geometry import BEVGrid
from pedpnp.training.callbacks import ActorGridCheck, off_grid_share

GRID = BEVGrid.centred(16, 16, 0.5)  # x, y in [-4, 4)


def brute(boxes, future, valid, g):
    off = total = 0
    for i, (x, y, h) in enumerate(boxes[:, :3]):
        for t in range(future.shape[1]):
            if not valid[i, t]:
                continue
            dx, dy = future[i, t] - (x, y)
            ax, ay = math.cos(h) * dx + math.sin(h) * dy, -math.sin(h) * dx + math.cos(h) * dy
            total += 1
            off += not (g.x_min <= ax < g.x_max and g.y_min <= ay < g.y_max)
    return off / total


def test_heading_turns_the_target_into_the_actor_frame():
    boxes = np.array([[1.0, 2.0, math.pi / 2, 0.6, 0.6]])
    future = np.array([[[1.0, 5.0], [1.0, 7.0]]])  # 3 m then 5 m ahead along +y = its heading
    share, final, pairs = off_grid_share(boxes, future, np.ones((1, 2), bool), GRID)
    assert (share, final, pairs) == (0.5, 1.0, 2)
    shifted = BEVGrid.centred(16, 16, 0.5, offset_x=2.0)  # x in [-2, 6): now both inside
    assert off_grid_share(boxes, future, np.ones((1, 2), bool), shifted)[0] == 0.0


def test_matches_a_brute_force_loop_and_ignores_invalid_steps():
    rng = np.random.default_rng(0)
    boxes = np.concatenate([rng.uniform(-10, 10, (40, 2)), rng.uniform(-3, 3, (40, 1))], 1)
    future = boxes[:, None, :2] + rng.normal(0, 4, (40, 5, 2))
    valid = rng.random((40, 5)) > 0.2
    share, _, pairs = off_grid_share(boxes, future, valid, GRID)
    assert pairs == int(valid.sum())
    assert share == pytest.approx(brute(boxes, future, valid, GRID))
    assert math.isnan(off_grid_share(boxes[:0], future[:0], valid[:0], GRID)[0])


def test_the_callback_warns_above_the_limit(caplog):
    frame = SimpleNamespace(
        gt_boxes=np.array([[0.0, 0.0, 0.0, 0.6, 0.6]]),
        gt_future=np.array([[[2.0, 0.0], [9.0, 0.0]]]),
        gt_future_valid=np.ones((1, 2), bool),
    )
    trainer = SimpleNamespace(
        datamodule=SimpleNamespace(datasets={"train": SimpleNamespace(frames=[frame])}),
        logger=None,
        is_global_zero=True,
    )
    with caplog.at_level(logging.INFO, logger="pedpnp.training.callbacks"):
        ActorGridCheck(max_share=0.6).on_fit_start(trainer, SimpleNamespace(actor_grid=GRID))
        assert caplog.records[-1].levelno == logging.INFO and "50.00%" in caplog.text
        ActorGridCheck(max_share=0.01).on_fit_start(trainer, SimpleNamespace(actor_grid=GRID))
        assert caplog.records[-1].levelno == logging.WARNING
