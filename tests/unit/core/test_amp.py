"""The mixed-precision boundary: bf16 autocast inside the network, float32 outputs and scoring."""

import dataclasses
import math
import warnings
from pathlib import Path

import pytest
import torch
from tests.helpers.config import compose_config
from tests.helpers.paths import CONF

from pedpnp.core.amp import full_precision, upcast
from pedpnp.core.geometry import BEVGrid
from pedpnp.models.motion.discretize import covariance, gaussian_mixture_pmf, kde_pmf

MODELS = [p.stem for p in sorted((CONF / "model").glob("*.yaml")) if not p.stem.startswith("_")]
GRID = BEVGrid.centred(12, 12, 0.5)


def bf16():
    return torch.autocast("cpu", dtype=torch.bfloat16)


def test_upcast_widens_half_types_only():
    x = torch.ones(3, dtype=torch.bfloat16)
    assert upcast(x).dtype == torch.float32
    assert upcast(x.half()).dtype == torch.float32
    y, z = torch.ones(3), torch.ones(3, dtype=torch.float64)
    assert upcast(y) is y and upcast(z) is z


def test_full_precision_turns_autocast_off():
    a = torch.randn(4, 4)
    with bf16():
        assert (a @ a).dtype == torch.bfloat16
        with full_precision(a.device):
            assert (a @ a).dtype == torch.float32


def test_discretisers_give_the_same_pmf_under_autocast():
    g = torch.Generator().manual_seed(0)
    mean = torch.randn(5, 3, 2, generator=g) * 1.5
    std = 0.2 + torch.rand(5, 3, 2, generator=g)
    cov = covariance(std, torch.rand(5, 3, generator=g) - 0.5)
    w = torch.softmax(torch.randn(5, 3, generator=g), -1)
    samples = torch.randn(4, 20, 2, generator=g)
    ref = gaussian_mixture_pmf(w, mean, cov, GRID), kde_pmf(samples, GRID)
    with bf16():
        got = gaussian_mixture_pmf(w, mean, cov, GRID), kde_pmf(samples, GRID)
    for r, x in zip(ref, got, strict=True):
        assert x.dtype == torch.float32
        assert torch.equal(r, x)


@pytest.fixture(scope="module")
def smoke_batches(tmp_path_factory):
    from pedpnp.training.factory import build

    cache = tmp_path_factory.mktemp("cache")
    dm, _ = build(smoke_config("fcn", cache))
    dm.prepare_data()
    dm.setup("fit")
    return cache, next(iter(dm.train_dataloader())), next(iter(dm.test_dataloader()))


def smoke_config(model: str, cache: Path):
    return compose_config(f"model={model}", "scale=smoke", f"data.cache_dir={cache}")


def run(model: str, cache: Path, train_batch, test_batch, autocast: bool) -> dict:
    """One training step (with backward) and one test batch of a fresh seed-0 model."""
    from pedpnp.training.factory import build

    torch.manual_seed(0)
    _, module = build(smoke_config(model, cache))
    # an untrained model: keep every candidate
    module.net.detection = dataclasses.replace(module.net.detection, score_threshold=0.0)
    ctx = bf16() if autocast else torch.autocast("cpu", enabled=False)
    with warnings.catch_warnings():
        warnings.filterwarnings(
            "ignore", message=".*self.log.*|.*self.trainer.*|.*before the ``update``"
        )
        with ctx:
            loss = module.training_step(train_batch, 0)
            loss.backward()
            module.eval()
            with torch.no_grad():
                det, out = module(test_batch.lidar, test_batch.map)
                module._eval_step(test_batch, "test")
    values, _ = module.summary("test")
    grads = [p.grad for p in module.parameters() if p.grad is not None]
    return {
        "loss": float(loss.detach()),
        "grads_finite": all(bool(torch.isfinite(g).all()) for g in grads),
        "dtypes": {det.scores.dtype, out.scene.dtype, out.p_agg.dtype, out.motion.pmf().dtype},
        "values": values,
    }


@pytest.mark.parametrize("model", MODELS)
def test_every_model_trains_and_evaluates_under_bf16_autocast(model, smoke_batches):
    cache, train_batch, test_batch = smoke_batches
    ref = run(model, cache, train_batch, test_batch, autocast=False)
    got = run(model, cache, train_batch, test_batch, autocast=True)
    assert math.isfinite(got["loss"]) and got["grads_finite"]
    assert got["dtypes"] == {torch.float32}  # heads hand on float32, scoring stays float32
    assert got["loss"] == pytest.approx(ref["loss"], rel=0.1)
    # the same metrics are defined (NaN where fp32 is NaN too, e.g. no true positive)
    assert set(got["values"]) == set(ref["values"])
    for key, v in ref["values"].items():
        assert math.isfinite(got["values"][key]) == math.isfinite(v), key
