"""The dataset-neutral frame spec: coercion, derived grid and steps, one clear message per bad field."""

from __future__ import annotations

import pytest

from pedpnp.core.geometry import BEVGrid
from pedpnp.data.spec import SPEC_FIELDS, FrameSpec, frame_spec


def test_defaults_coercion_and_derived_values():
    s = FrameSpec(x_min=-10, x_max=10, y_min=-8, y_max=8, resolution=0.5, num_sweeps=3, horizon=2)
    assert isinstance(s.x_min, float) and isinstance(s.horizon, float) and s.num_sweeps == 3
    assert s.grid == BEVGrid(-10.0, 10.0, -8.0, 8.0, 0.5)
    assert s.num_future == 4 and s.spec == s
    assert tuple(s.spec_dict()) == SPEC_FIELDS
    assert frame_spec(s.spec_dict()) == s and frame_spec(s) == s


@pytest.mark.parametrize(
    ("kw", "message"),
    [
        ({"resolution": 0}, "FrameSpec: resolution=0.0 must be > 0"),
        ({"x_max": 20.1}, "FrameSpec: input grid is invalid"),
        ({"num_sweeps": 0}, "FrameSpec: num_sweeps=0 must be a positive integer"),
        ({"num_sweeps": 2.5}, "num_sweeps=2.5 must be a positive integer"),
        ({"num_sweeps": 300}, "num_sweeps=300 must be <= 256"),
        ({"dt": 0}, "FrameSpec: dt=0.0 must be > 0"),
        ({"horizon": 3.2}, "horizon=3.2 must be a whole multiple of dt=0.5"),
        ({"x_min": "left"}, "FrameSpec: x_min='left' must be a number"),
        ({"y_max": float("inf")}, "y_max=inf must be finite"),
    ],
)
def test_bad_values_are_refused_with_a_named_message(kw, message):
    with pytest.raises(ValueError) as err:
        FrameSpec(**kw)
    assert message in str(err.value)


def test_unknown_keys_are_named():
    with pytest.raises(ValueError, match=r"data.spec: unknown key\(s\) beams; allowed: x_min"):
        frame_spec({"beams": 3})
