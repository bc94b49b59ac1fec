"""The crowd: signals (wait at red at the kerb, cross at green), jaywalking rate, groups."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from pedpnp.data.simtown import SimConfig
from pedpnp.data.simtown.agents import (
    B_JAYWALKING,
    CROSS,
    SIM_DT,
    WAIT,
    CrowdParams,
    simulate_agents,
)
from pedpnp.data.simtown.generate import simulate_world
from pedpnp.data.simtown.world import G_MID, Signals, make_world

SMALL = SimConfig(
    x_min=-12.0,
    x_max=12.0,
    y_min=-12.0,
    y_max=12.0,
    resolution=0.5,
    num_sweeps=2,
    horizon=2.0,
    dt=0.5,
    frames_per_scene=4,
    frame_stride=1.0,
    num_pedestrians=30,
    beams=8,
    azimuth_steps=90,
)


def _mid_block_world():
    """A street with a signalled mid-block crosswalk at x = 0 and the intersection far away."""
    w = make_world(np.random.default_rng(3), -60.0, 60.0, 0, (200.0, 200.0), (-60.0, 60.0))
    w.crosswalks = np.concatenate([w.crosswalks[:4], [[0.0, 0.0, 2.0, w.curb, float(G_MID)]]], 0)
    # walk shown only for t in [8, 14) s
    w.signals = Signals(10.0, 10.0, 0.0, mid_cycle=20.0, mid_walk=6.0, mid_offset=12.0)
    return w


def test_pedestrians_wait_at_red_at_the_kerb_and_cross_at_green():
    w = _mid_block_world()
    params = CrowdParams(
        num=20, crossing_prob=1.0, standing_prob=0.0, jaywalk_prob=0.0, group_prob=0.0,
        spawn_rate=0.0, num_cars=0,
    )  # fmt: skip
    steps = 200
    peds, _, _ = simulate_agents(
        w, np.random.default_rng(0), params, steps, region=(-4.0, 4.0, 12.0), ego_start=(-500, 0)
    )
    mode, xy, alive = peds.mode, peds.xy, peds.alive
    green_from = round(8.0 / SIM_DT)
    starts = np.flatnonzero((mode[0] != CROSS) & alive[0])
    # nobody (who did not start on the road) starts crossing before the walk signal
    began = (mode[1:] == CROSS) & (mode[:-1] == WAIT)
    first = np.where(began.any(0), began.argmax(0) + 1, -1)[starts]
    assert (first[first >= 0] >= green_from).all()
    assert ((first >= green_from) & (first < green_from + 15)).sum() >= 2  # and go at green
    # waiters stand still at the kerb while red
    waiting = starts[(mode[green_from - 30 : green_from, starts] == WAIT).all(0)]
    at_kerb = np.abs(np.abs(xy[green_from - 30, waiting, 1]) - (w.curb + 0.35)) < 0.3
    waiting = waiting[at_kerb]  # (others queue behind them)
    assert waiting.size >= 2
    seg = xy[green_from - 30 : green_from, waiting]
    assert np.abs(seg - seg[0]).max() < 0.05
    # and end up on the far side
    crossed = starts[(first >= 0) & (first < green_from + 20)]  # started in the first 2 s
    y0 = xy[green_from - 1, crossed, 1]
    y_end = xy[-1, crossed, 1]
    assert crossed.size >= 2
    assert (np.sign(y0) != np.sign(y_end)).all()
    assert (np.abs(y_end) > w.curb).mean() >= 0.75  # a few wait behind the far-side queue


def _behaviours(cfg, seeds):
    from pedpnp.data.simtown.generate import render_frames

    out = []
    for s in seeds:
        world, peds, ego, cars, rng = simulate_world(cfg, s)
        out.append((world, peds, render_frames(cfg, world, peds, ego, rng, s, cars)))
    return out


@pytest.mark.parametrize("rate", [0.0, 1.0])
def test_jaywalkers_exist_only_when_the_rate_allows(rate):
    cfg = replace(SMALL, jaywalk_prob=rate, frames_per_scene=6)
    jay = 0
    for world, peds, frames in _behaviours(cfg, [0, 1, 2]):
        jay += int(((peds.behaviour & B_JAYWALKING) > 0).sum())
        for f in frames:
            assert (((f.extras["behaviour"] & B_JAYWALKING) > 0).sum() > 0) <= (rate > 0)
        if rate == 0:
            # every crosser (leader) is on a crosswalk or the sidewalk, never elsewhere on the road
            lead = peds.leader == np.arange(len(peds.leader))
            on = (peds.mode == CROSS) & peds.alive & lead[None]
            p = peds.xy[on]
            road = world.on_road(p)
            ok = (world.crosswalk_at(p, margin=-0.6) >= 0) | ~road
            assert ok.all()
    assert (jay > 0) == (rate > 0)


def test_groups_stay_together():
    cfg = replace(SMALL, group_prob=1.0)
    for _, peds, _frames in _behaviours(cfg, [4, 5]):
        follower = peds.leader != np.arange(len(peds.leader))
        assert follower.sum() >= 5
        both = peds.alive[:, follower] & peds.alive[:, peds.leader[follower]]
        d = np.linalg.norm(peds.xy[:, follower] - peds.xy[:, peds.leader[follower]], axis=-1)
        assert both.sum() > 100
        assert d[both].max() < 2.5
        assert np.median(d[both]) < 1.2
