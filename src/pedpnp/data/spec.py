"""The dataset-neutral frame spec: which input grid, how many sweeps, how far and how finely ahead.

Every dataset (SimTown, ETH/UCY replay, nuScenes) produces frames to a :class:`FrameSpec`; the
base DataModule builds its grids and voxelizer from it. The YAML spelling is ``data.spec.*``
(``conf/data/*.yaml``; SimTown and UCY interpolate the top-level ``grid.*`` keys), while a
dataset's own knobs live beside it (SimTown's simulator and sensor: ``data.sim.*``).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

from pedpnp.core.geometry import BEVGrid

#: The most LiDAR sweeps a frame may stack (the sweep index is stored as uint8).
MAX_SWEEPS = 256


@dataclass
class FrameSpec:
    """Input grid ``[x_min, x_max) x [y_min, y_max)`` at ``resolution`` metres, ``num_sweeps``
    stacked LiDAR sweeps, labels ``horizon`` seconds ahead every ``dt`` seconds.

    Values are coerced (ints to floats and back) and checked on construction; a bad one raises a
    ``ValueError`` that names the field, its value and what is allowed. ``FrameSpec(**hydra_dict)``
    works.
    """

    x_min: float = -20.0
    x_max: float = 20.0
    y_min: float = -20.0
    y_max: float = 20.0
    resolution: float = 0.25
    num_sweeps: int = 5
    horizon: float = 3.0
    dt: float = 0.5

    def __post_init__(self) -> None:
        self._check_spec(type(self).__name__)

    def _check_spec(self, owner: str) -> None:
        """Coerce and validate the spec fields; messages start with ``owner``."""
        for name in ("x_min", "x_max", "y_min", "y_max", "resolution", "horizon", "dt"):
            v = getattr(self, name)
            try:
                v = float(v)
            except (TypeError, ValueError) as e:
                raise ValueError(f"{owner}: {name}={v!r} must be a number") from e
            if not math.isfinite(v):
                raise ValueError(f"{owner}: {name}={v!r} must be finite")
            setattr(self, name, v)
        if self.resolution <= 0:
            raise ValueError(f"{owner}: resolution={self.resolution!r} must be > 0")
        try:
            self.grid  # noqa: B018
        except ValueError as e:
            raise ValueError(f"{owner}: input grid is invalid: {e}") from e
        n = self.num_sweeps
        if isinstance(n, bool) or not isinstance(n, int | float) or int(n) != n or n < 1:
            raise ValueError(f"{owner}: num_sweeps={n!r} must be a positive integer")
        if n > MAX_SWEEPS:
            raise ValueError(f"{owner}: num_sweeps={n!r} must be <= {MAX_SWEEPS}")
        self.num_sweeps = int(n)
        for name in ("dt", "horizon"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{owner}: {name}={getattr(self, name)!r} must be > 0")
        t = self.horizon / self.dt
        if abs(t - round(t)) > 1e-6:
            raise ValueError(
                f"{owner}: horizon={self.horizon!r} must be a whole multiple of dt={self.dt!r}"
            )

    @property
    def grid(self) -> BEVGrid:
        """The input grid."""
        return BEVGrid(self.x_min, self.x_max, self.y_min, self.y_max, self.resolution)

    @property
    def num_future(self) -> int:
        """``T``: future steps per label."""
        return round(self.horizon / self.dt)

    @property
    def spec(self) -> FrameSpec:
        """The plain :class:`FrameSpec` part (of a subclass such as SimTown's ``SimConfig``)."""
        return FrameSpec(**{name: getattr(self, name) for name in SPEC_FIELDS})

    def spec_dict(self) -> dict[str, Any]:
        """The spec fields as a plain dict (for hashes and manifests)."""
        return asdict(self.spec)


#: The field names of :class:`FrameSpec`, in order.
SPEC_FIELDS: tuple[str, ...] = tuple(FrameSpec.__dataclass_fields__)


def frame_spec(spec: FrameSpec | dict[str, Any]) -> FrameSpec:
    """``spec`` as a :class:`FrameSpec` (a mapping of its fields, e.g. ``data.spec``, is built)."""
    if isinstance(spec, FrameSpec):
        return spec.spec
    unknown = sorted(set(spec) - set(SPEC_FIELDS))
    if unknown:
        raise ValueError(
            f"data.spec: unknown key(s) {', '.join(unknown)}; allowed: {', '.join(SPEC_FIELDS)}"
        )
    return FrameSpec(**dict(spec))
