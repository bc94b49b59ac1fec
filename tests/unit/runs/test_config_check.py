"""Bad configs get one clear message naming key, value and what is allowed (table-driven)."""

import subprocess
import sys

import pytest
from tests.helpers.config import compose_config

from pedpnp.runs.config_check import ConfigError, check_config
from pedpnp.training.factory import build

# (overrides, text the message must contain)
BAD = [
    (["+model.foo=1"], "model.foo = 1: unknown key"),
    (["model.state_channels=abc"], "model.state_channels = 'abc': expected int"),
    (["model.coordconv=3"], "model.coordconv = 3: expected bool"),
    (["+backbone.depth=3"], "backbone.depth = 3: unknown key"),
    (["backbone.header_width=wide"], "backbone.header_width = 'wide': expected int"),
    (["+trainer.max_epoch=3"], "trainer.max_epoch = 3: unknown key"),
    (["+data.sim.num_peds=3"], "data.sim.num_peds = 3: unknown key; allowed:"),
    (["data.sim.beams=many"], "data.sim.beams = 'many': expected int"),
    (["+data.voxel.z_step=0.1"], "data.voxel.z_step = 0.1: unknown key"),
    (["+loss.lambda5=1"], "loss.lambda5 = 1: unknown key"),
    (["+detection.iou=0.5"], "detection.iou = 0.5: unknown key"),
    (["detection.score_threshold=1.5"], "detection.score_threshold = 1.5: must lie in [0, 1)"),
    (["detection.nms_radius=-0.3"], "detection.nms_radius = -0.3: must be > 0"),
    (["detection.max_detections=0"], "detection.max_detections = 0: must be >= 1"),
    (["grid.horizon=3.2"], "grid.horizon = 3.2: must be a whole multiple of grid.dt"),
    (["grid.dt=0"], "grid.dt = 0: must be > 0"),
    (["grid.x_max=21.0"], "must be a multiple of 8 cells"),
    (["grid.num_sweeps=0"], "grid.num_sweeps = 0: must be >= 1"),
    (["optim.lr=-1e-3"], "optim.lr = -0.001: must be > 0"),
    (["match_radius=0"], "match_radius = 0: must be > 0 metres"),
    (["optimized_mode=best"], "optimized_mode = 'best': allowed: min, max"),
    (["++metrics.recall_point=1.2"], "metrics.recall_point = 1.2: must lie in (0, 1)"),
    (["metrics.ap_thresholds=[0.5,-1]"], "every threshold must be > 0"),
    (["loss.hard_negative_ratio=0"], "loss.hard_negative_ratio = 0: must be > 0"),
    (["+oops=1"], "oops = 1: unknown top-level key"),
    (["actor_grid.height=0"], "height, width >= 1"),
    (["resume=maybe"], "resume = 'maybe': expected bool"),
    (["ckpt_every_n_steps=-1"], "ckpt_every_n_steps = -1: expected an int >= 0"),
    (["nan_policy=ignore"], "nan_policy = 'ignore': allowed: stop, skip"),
    (
        ["trainer.precision=bf17"],
        "trainer.precision = 'bf17': allowed: 32-true (default), bf16-mixed",
    ),
    (["trainer.precision=bf16-true"], "trainer.precision = 'bf16-true': allowed:"),
]
# Range errors the classes themselves raise when built (still one named message).
BAD_AT_BUILD = [
    (["loss.weights.scene=-1"], "scene must be >= 0"),
    (["curriculum.floor=0.5", "curriculum.start=0.2"], "floor"),
    (["data.spec.horizon=2.2"], "horizon"),
    (["data.sim.num_pedestrians=-3"], "num_pedestrians"),
    (["model=sagnn", "model.actor_scene=false"], "scene node"),
]


def composed(overrides: list[str]):
    return compose_config("scale=smoke", *overrides)


def test_the_shipped_configs_pass():
    for model in ("fcn", "fcn_coordconv", "sagnn_no_scene", "sagnn_no_s2a", "sagnn"):
        for scale in ("smoke", "cpu", "paper"):
            check_config(compose_config(f"model={model}", f"scale={scale}"))


@pytest.mark.parametrize(("overrides", "message"), BAD, ids=[" ".join(o) for o, _ in BAD])
def test_bad_config_is_refused_with_a_named_message(overrides, message):
    with pytest.raises(ConfigError) as err:
        check_config(composed(overrides))
    assert message in str(err.value)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize(("overrides", "message"), BAD_AT_BUILD)
def test_bad_values_are_refused_when_built(cfg_smoke, overrides, message):
    cfg = cfg_smoke(*overrides)  # a private cache folder: nothing a build writes is shared
    check_config(cfg)
    with pytest.raises(Exception) as err:
        build(cfg)
    text = str(err.value.__cause__ or err.value)
    assert message in text


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("model=nope", "Could not find 'model/nope'"),
        ("+model.foo=1", "model.foo = 1: unknown key"),
        ("loss.weights.scene=-1", "scene must be >= 0"),
    ],
)
def test_cli_exits_2_with_one_message_and_no_traceback(tmp_path, override, message):
    proc = subprocess.run(
        [sys.executable, "-m", "pedpnp.train", "scale=smoke", override],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
    )
    out = proc.stdout + proc.stderr
    assert proc.returncode == 2, out[-2000:]
    assert message in out
    assert "Traceback" not in out
    assert not (tmp_path / ".cache").exists()  # refused before any data was written
