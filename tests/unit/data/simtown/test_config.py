"""SimTown's config: validation, the spec / knobs split, and a cache key that must not move."""

from __future__ import annotations

from dataclasses import asdict, replace

import pytest

from pedpnp.data.simtown import SimConfig, SimKnobs, sim_config_hash
from pedpnp.data.spec import SPEC_FIELDS, FrameSpec


def test_config_validation_and_hydra_dict():
    with pytest.raises(ValueError, match="horizon"):
        SimConfig(horizon=3.2, dt=0.5)
    with pytest.raises(ValueError, match="dt"):
        SimConfig(dt=0.25, horizon=3.0)
    with pytest.raises(ValueError, match="dropout"):
        SimConfig(dropout=1.0)
    with pytest.raises(ValueError, match="grid"):
        SimConfig(x_max=20.1)
    with pytest.raises(ValueError, match="num_sweeps"):
        SimConfig(num_sweeps=0)
    with pytest.raises(ValueError, match="ego_speed"):
        SimConfig(ego_speed=[5.0, 1.0])
    with pytest.raises(ValueError, match="fov"):
        SimConfig(fov_up=-30.0)
    c = SimConfig(ego_speed=[1, 2])
    assert c.ego_speed == (1.0, 2.0)
    assert sim_config_hash(c) == sim_config_hash(SimConfig(ego_speed=(1.0, 2.0)))
    assert sim_config_hash(c) != sim_config_hash(replace(c, beams=16))
    assert SimConfig().num_future == 6


def test_from_parts_joins_spec_and_knobs_into_the_flat_config():
    spec = FrameSpec(x_min=-12.8, x_max=12.8, y_min=-12.8, y_max=12.8, resolution=0.4)
    c = SimConfig.from_parts(asdict(spec), {"beams": 16, "frames_per_scene": 2})
    assert c.spec == spec and isinstance(c, FrameSpec) and c.beams == 16
    assert c == SimConfig(**asdict(spec), beams=16, frames_per_scene=2)
    assert set(asdict(c)) == set(SPEC_FIELDS) | {f for f in SimKnobs.__dataclass_fields__}
    with pytest.raises(ValueError, match=r"data.sim: unknown key\(s\) horizon.*data.spec"):
        SimConfig.from_parts(spec, {"horizon": 2.0})
    with pytest.raises(ValueError, match=r"data.spec: unknown key\(s\) beams"):
        SimConfig.from_parts({"beams": 16}, {})


def test_cache_key_of_the_default_config_is_stable():
    """The default config is the cpu scale's SimTown data: its cache folder name (the hash of the
    flat field set and GENERATOR_VERSION) must not change when code moves; a change of the
    generator's output bumps the version and this value with it."""
    assert sim_config_hash(SimConfig()) == "c798c8e1fe4c"
