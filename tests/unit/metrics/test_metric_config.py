"""The metric config keys of the missed-pedestrian AP and of max recall: shipped, resolved, and
range-checked with one named message (pedpnp.runs.schema via check_config)."""

from __future__ import annotations

import pytest
from omegaconf import OmegaConf
from tests.helpers.config import compose_config

from pedpnp.runs.config_check import ConfigError, check_config
from pedpnp.runs.schema import MetricsConfig


def test_the_shipped_config_has_the_keys_and_the_data_radius():
    cfg = compose_config("scale=smoke")
    check_config(cfg)
    assert cfg.metrics.max_recall_min_prob == 0.01
    assert cfg.metrics.occupancy_radius == cfg.data.occupancy_radius  # one value, the data's
    moved = compose_config("scale=smoke", "data.occupancy_radius=0.45")
    assert moved.metrics.occupancy_radius == 0.45
    check_config(moved)


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("metrics.max_recall_min_prob=0", "metrics.max_recall_min_prob = 0: must lie in (0, 1]"),
        (
            "metrics.max_recall_min_prob=1.5",
            "metrics.max_recall_min_prob = 1.5: must lie in (0, 1]",
        ),
        ("metrics.max_recall_min_prob=abc", "metrics.max_recall_min_prob = 'abc': expected float"),
        ("data.occupancy_radius=-0.1", "metrics.occupancy_radius = -0.1: must be >= 0 metres"),
        ("metrics.occupancy_radius=-1", "metrics.occupancy_radius = -1: must be >= 0 metres"),
        ("metrics.coverage_threshold=1.2", "metrics.coverage_threshold = 1.2: must lie in [0, 1]"),
    ],
)
def test_a_bad_value_is_refused_with_a_named_message(override: str, message: str):
    with pytest.raises(ConfigError) as err:
        check_config(compose_config("scale=smoke", override))
    assert message in str(err.value) and "\n" not in str(err.value)


def test_a_missing_key_is_named():
    cfg = compose_config("scale=smoke")
    OmegaConf.set_struct(cfg, False)
    del cfg.metrics["max_recall_min_prob"]
    with pytest.raises(ConfigError, match=r"metrics\.max_recall_min_prob = None: missing"):
        check_config(cfg)


def test_the_schema_accepts_the_range_ends():
    base = OmegaConf.to_container(compose_config("scale=smoke").metrics, resolve=True)
    for key, value in (("max_recall_min_prob", 1.0), ("occupancy_radius", 0.0),
                       ("coverage_threshold", 0.0), ("coverage_threshold", 1.0)):  # fmt: skip
        MetricsConfig(**{**base, key: value})
    with pytest.raises(ConfigError, match="max_recall_min_prob = nan"):
        MetricsConfig(**{**base, "max_recall_min_prob": float("nan")})
