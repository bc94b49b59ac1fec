"""Bad configs get one clear message naming key, value and what is allowed (table-driven)."""

import subprocess
import sys

import pytest
import torch
from hydra import compose, initialize_config_dir
from tests.helpers.config import compose_config
from tests.helpers.paths import CONF

from pedpnp.runs.config_check import ConfigError, check_config, metric_keys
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
    (
        ["resume=maybe"],
        "resume = 'maybe': allowed: true (the newest run of this config), false, auto",
    ),
    (["resume=1"], "resume = 1: expected bool or str"),
    (["ckpt_every_n_steps=-1"], "ckpt_every_n_steps = -1: expected an int >= 0"),
    (["nan_policy=ignore"], "nan_policy = 'ignore': allowed: stop, skip"),
    (
        ["trainer.precision=bf17"],
        "trainer.precision = 'bf17': allowed: 32-true (default), bf16-mixed",
    ),
    (["trainer.precision=bf16-true"], "trainer.precision = 'bf16-true': allowed:"),
    # issue #21: each failed only after data generation or an epoch
    (["metrics.ap_bins=1"], "metrics.ap_bins = 1: must be >= 2"),
    (["detection.box_size=[0.6,0.6,0.6]"], "detection.box_size = [0.6, 0.6, 0.6]: needs 2 values"),
    (["detection.box_size=[0.6,0]"], "detection.box_size = [0.6, 0]: needs 2 values"),
    (["optimized_metric=val/nope"], "optimized_metric = 'val/nope': did you mean"),
    (["optimized_metric=scene_avg_map"], "did you mean val/scene_avg_map?"),
    (["optimized_metric=val/scene_ap_step9"], "optimized_metric = 'val/scene_ap_step9': "),
    (["grid.resolution=0.004"], "grid.resolution = 0.004: gives 6400 x 6400 = 40,960,000 input"),
    (
        ["trainer.devices=3", "trainer.accelerator=cpu"],
        "trainer.devices = 3: more than one process needs a DDP trainer",
    ),
    (["trainer.devices=0"], "trainer.devices = 0: expected an int >= 1"),
    (["data.batch_size=0"], "data.batch_size = 0: expected an int >= 1"),
    (["data.batch_size=-1"], "data.batch_size = -1: expected an int >= 1"),
    (["data.num_workers=-1"], "data.num_workers = -1: expected an int >= 0"),
    (["seed=abc"], "seed = 'abc': expected int"),
    (["seed=1.5"], "seed = 1.5: expected int"),
    (["model.state_channels=0"], "model.state_channels = 0: must be >= 1"),
    (["trainer.max_epochs=0"], "trainer.max_epochs = 0: expected an int >= 1"),
    (["trainer.max_epochs=-1"], "trainer.max_epochs = -1: expected an int >= 1"),
]
# The model option's defining switches (needs the picked options: cfg.hydra.runtime.choices).
BAD_SWITCHES = [
    (
        ["model=sagnn_no_s2a", "model.scene_actor=true"],
        "model.scene_actor = True: model=sagnn_no_s2a is defined by scene_actor=False "
        "(its runs are tagged sagnn_no_s2a); use model=sagnn",
    ),
    (["model=fcn", "model.coordconv=true"], "use model=fcn_coordconv"),
    (["model=sagnn", "model.actor_scene=false"], "no model option has these switches"),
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


def composed_with_choices(overrides: list[str]):
    """Like :func:`composed`, with the ``hydra`` node (``hydra.runtime.choices``)."""
    with initialize_config_dir(version_base="1.3", config_dir=str(CONF)):
        return compose("config", overrides=["scale=smoke", *overrides], return_hydra_config=True)


def test_the_shipped_configs_pass():
    for model in ("fcn", "fcn_coordconv", "sagnn_no_scene", "sagnn_no_s2a", "sagnn"):
        for scale in ("smoke", "cpu", "paper"):
            check_config(compose_config(f"model={model}", f"scale={scale}"))
            check_config(composed_with_choices([f"model={model}", f"scale={scale}"]))


def test_every_validation_key_is_a_valid_optimized_metric():
    cfg = composed([])
    for key in metric_keys(cfg):
        check_config(composed([f"optimized_metric={key}"]))
        break  # one full check; the rest only against the key list
    assert "val/scene_avg_map" in metric_keys(cfg)
    assert "val/motion_min_rmse_25" in metric_keys(cfg)
    assert "val/scene_ap_step4" in metric_keys(cfg)  # smoke: 2.0 s / 0.5 s = 4 steps


@pytest.mark.parametrize(("overrides", "message"), BAD_SWITCHES)
def test_an_ablation_switch_flipped_back_is_refused(overrides, message):
    with pytest.raises(ConfigError) as err:
        check_config(composed_with_choices(overrides))
    assert message in str(err.value)
    check_config(composed_with_choices(overrides), choices={})  # no option known: no rule


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a GPU")
def test_gpu_accelerator_without_a_gpu_is_refused():
    with pytest.raises(ConfigError, match=r"trainer.accelerator = 'gpu': no GPU is visible"):
        check_config(composed(["trainer.accelerator=gpu"]))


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
        ("model=nope", "model = 'nope': no such option of model; available: drfnet, fcn,"),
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


# One per path: composition (unknown option, mistyped key) and each kind of check_config rule.
ONE_LINE = [
    (["model=nope"], "config error: model = 'nope': no such option of model; available: drfnet"),
    (
        ["scale=huge"],
        "config error: scale = 'huge': no such option of scale; available: cpu, paper",
    ),
    (
        ["model.state_channel=3"],
        "config error: model.state_channel = 3: unknown key; did you mean model.state_channels?",
    ),
    (["optimized_metric=val/nope"], "config error: optimized_metric = 'val/nope': "),
    (["grid.resolution=0.004"], "config error: grid.resolution = 0.004: gives 6400 x 6400"),
    (["trainer.devices=3", "trainer.accelerator=cpu"], "config error: trainer.devices = 3: "),
    (["data.batch_size=0"], "config error: data.batch_size = 0: expected an int >= 1"),
    (
        ["model=sagnn_no_s2a", "model.scene_actor=true"],
        "config error: model.scene_actor = True: model=sagnn_no_s2a is defined by",
    ),
]


@pytest.mark.parametrize(("overrides", "message"), ONE_LINE, ids=[" ".join(o) for o, _ in ONE_LINE])
def test_cli_exits_2_with_exactly_one_config_error_line_on_stderr(tmp_path, overrides, message):
    proc = subprocess.run(
        [sys.executable, "-m", "pedpnp.train", "scale=smoke", *overrides],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2, (proc.stdout + proc.stderr)[-2000:]
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    errors = [line for line in lines if line.startswith("config error:")]
    assert len(errors) == 1 and errors[0] == lines[-1], proc.stderr[-2000:]
    assert errors[0].startswith(message)
    assert "Traceback" not in proc.stdout + proc.stderr
    assert not (tmp_path / ".cache").exists()  # refused before any data was written
    assert not (tmp_path / "outputs").exists()  # and before Hydra started the run


def test_a_password_in_the_tracking_uri_is_redacted_in_the_message():
    from pedpnp.runs.config_check import redact_uri

    assert (
        redact_uri("https://ann:s3cret@mlflow.example.org/")
        == "https://ann:***@mlflow.example.org/"
    )
    assert redact_uri("https://ann@mlflow.example.org/") == "https://ann@mlflow.example.org/"
    assert redact_uri("sqlite:////tmp/a:b/mlflow.db") == "sqlite:////tmp/a:b/mlflow.db"
    assert redact_uri("http://localhost:5000") == "http://localhost:5000"  # a port, not a password


def test_mlflow_telemetry_is_off_unless_asked_for():
    import subprocess
    import sys

    probe = "import os, pedpnp; print(os.environ.get('MLFLOW_DISABLE_TELEMETRY'))"

    def run(**env: str) -> str:
        import os

        base = {
            k: v
            for k, v in os.environ.items()
            if k not in ("MLFLOW_DISABLE_TELEMETRY", "PEDPNP_MLFLOW_TELEMETRY")
        }
        out = subprocess.run(
            [sys.executable, "-c", probe],
            env={**base, **env},
            capture_output=True,
            text=True,
            check=True,
        )
        return out.stdout.strip()

    assert run() == "true"
    assert run(PEDPNP_MLFLOW_TELEMETRY="1") == "None"
    assert run(MLFLOW_DISABLE_TELEMETRY="false") == "false"  # the user's own setting wins
