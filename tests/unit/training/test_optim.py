"""The optimiser and learning-rate schedule groups: what each option builds, and its checks."""

from __future__ import annotations

import math
import re

import pytest
import torch
from tests.helpers.config import compose_config
from tests.helpers.factories import make_module

from pedpnp.runs.config_check import ConfigError, check_config
from pedpnp.runs.schema import OPTIMIZER_NAMES, SCHEDULER_KEYS
from pedpnp.training.factory import module_hparams
from pedpnp.training.optim import OPTIMIZERS, SCHEDULERS, make_optimizer, make_scheduler


def test_the_schema_names_are_the_built_ones() -> None:
    assert tuple(OPTIMIZERS) == OPTIMIZER_NAMES and tuple(SCHEDULER_KEYS) == SCHEDULERS


def rates(schedule, optimizer, steps: int) -> list[float]:
    out = [optimizer.param_groups[0]["lr"]]
    for _ in range(steps):
        optimizer.step()
        schedule.step()
        out.append(optimizer.param_groups[0]["lr"])
    return out


def test_cosine_decays_to_its_floor_at_the_last_step() -> None:
    opt = make_optimizer([torch.zeros(1, requires_grad=True)], "adam", lr=0.1)
    lr = rates(make_scheduler(opt, {"name": "cosine", "min_lr_ratio": 0.1}, 10), opt, 10)
    expected = [0.01 + 0.5 * (0.1 - 0.01) * (1 + math.cos(math.pi * t / 10)) for t in range(11)]
    assert lr == pytest.approx(expected)


def test_onecycle_peaks_at_lr_after_pct_start_of_the_steps() -> None:
    opt = make_optimizer([torch.zeros(1, requires_grad=True)], "adamw", lr=0.2)
    lr = rates(make_scheduler(opt, {"name": "onecycle", "pct_start": 0.25}, 20), opt, 19)
    assert lr[0] == pytest.approx(0.2 / 25) and max(lr) == pytest.approx(0.2)
    assert lr.index(max(lr)) == 4  # step 0.25 * 20 - 1
    assert lr[-1] < lr[0]


def test_none_is_no_schedule_and_unknown_names_are_refused() -> None:
    opt = make_optimizer([torch.zeros(1, requires_grad=True)])
    assert isinstance(opt, torch.optim.Adam) and make_scheduler(opt, None, 5) is None
    assert make_scheduler(opt, {"name": "none"}, 0) is None
    with pytest.raises(ValueError, match=r"optim\.name = 'sgd'"):
        make_optimizer([torch.zeros(1, requires_grad=True)], "sgd")
    with pytest.raises(ValueError, match=r"scheduler\.name = 'step'"):
        make_scheduler(opt, {"name": "step"}, 5)


def test_the_default_config_is_the_papers_fixed_rate_adam() -> None:
    cfg = compose_config("scale=smoke")
    hp = module_hparams(cfg, _grid(cfg), 3, 2, 6)
    assert hp["lr"] == cfg.optim.lr and hp["optim"] == {
        "name": "adam", "weight_decay": 0.0, "betas": [0.9, 0.999]
    }  # fmt: skip
    assert hp["scheduler"] == {"name": "none"}


def _grid(cfg):
    from pedpnp.core.geometry import BEVGrid

    g = cfg.grid
    return BEVGrid(g.x_min, g.x_max, g.y_min, g.y_max, g.resolution)


def test_the_module_builds_what_the_config_says() -> None:
    module = make_module()
    assert type(module.configure_optimizers()) is torch.optim.Adam  # a checkpoint's default
    module = make_module()
    module.optim_cfg = {"name": "adamw", "weight_decay": 0.05, "betas": [0.8, 0.99]}
    module.scheduler_cfg = {"name": "cosine", "min_lr_ratio": 0.5}
    module._trainer = type("T", (), {"estimated_stepping_batches": 12})()
    out = module.configure_optimizers()
    opt, sched = out["optimizer"], out["lr_scheduler"]
    assert type(opt) is torch.optim.AdamW and opt.param_groups[0]["weight_decay"] == 0.05
    assert opt.param_groups[0]["betas"] == (0.8, 0.99)
    assert sched["interval"] == "step" and sched["scheduler"].T_max == 12


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (("optim.name=sgd",), "optim.name = 'sgd': allowed: adam, adamw"),
        (("optim.weight_decay=-1",), "optim.weight_decay = -1"),
        (("optim.betas=[0.9]",), "optim.betas = [0.9]: needs 2 values in [0, 1)"),
        (("scheduler=cosine", "scheduler.min_lr_ratio=2"), "scheduler.min_lr_ratio = 2"),
        (("scheduler=onecycle", "scheduler.pct_start=1"), "scheduler.pct_start = 1"),
        (("scheduler=cosine", "+scheduler.pct_start=0.3"), "unknown key of scheduler=cosine"),
    ],
)
def test_bad_optimiser_and_schedule_values_are_config_errors(overrides, message) -> None:
    with pytest.raises(ConfigError, match=re.escape(message)):
        check_config(compose_config("scale=smoke", *overrides), choices={})
