"""SimTown's configuration: the dataset-neutral :class:`~pedpnp.data.spec.FrameSpec` plus the
simulator's own knobs (:class:`SimKnobs`: scene length, crowd, traffic, ego, LiDAR).

YAML: ``data.spec.*`` holds the frame spec, ``data.sim.*`` the knobs; :meth:`SimConfig.from_parts`
joins them. The flat field set (and so :func:`sim_config_hash`, the cache folder key) is the one
SimTown always had.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any

from pedpnp.core.io import stable_hash
from pedpnp.data.lidar import LIDAR_PRESETS, LidarSpec
from pedpnp.data.spec import FrameSpec, frame_spec

from .agents import SIM_DT

#: Bump when the generator's output changes for the same config (invalidates caches).
#: v2: intersection with signals, moving cars, groups, jaywalkers, behaviour labels, 13 map channels.
#: v3: scenes carry ``gt_velocity`` (the constant-velocity reference); frames otherwise identical.
GENERATOR_VERSION = 3


def sim_steps(name: str, value: float, allow_zero: bool = False) -> int:
    """``value`` seconds as a whole number of simulation steps, or a ValueError naming the field."""
    n = value / SIM_DT
    if abs(n - round(n)) > 1e-6 or round(n) < (0 if allow_zero else 1):
        raise ValueError(
            f"SimConfig: {name}={value!r} must be a {'non-negative' if allow_zero else 'positive'} "
            f"multiple of the simulation step {SIM_DT} s"
        )
    return round(n)


@dataclass
class SimKnobs:
    """The simulator's own settings (``data.sim.*``): everything but the frame spec."""

    sweep_dt: float = 0.1
    frames_per_scene: int = 8
    frame_stride: float = 1.0
    num_pedestrians: int = 40
    crossing_prob: float = 0.5
    standing_prob: float = 0.1
    jaywalk_prob: float = 0.15
    group_prob: float = 0.3
    spawn_rate: float = 1.2
    num_parked_cars: int = 10
    num_moving_cars: int = 6
    ego_speed: tuple[float, float] = (0.0, 8.0)
    ego_stop_prob: float = 0.2
    #: ``custom`` (``beams`` evenly over ``fov_down..fov_up``) or a preset of
    #: :data:`~pedpnp.data.lidar.LIDAR_PRESETS` (``hdl32``, ``hdl64``, ``vlp16``), which sets
    #: ``beams``, ``fov_up`` and ``fov_down``.
    lidar_model: str = "custom"
    beams: int = 32
    fov_up: float = 3.0
    fov_down: float = -25.0
    azimuth_steps: int = 720
    max_range: float = 60.0
    range_noise: float = 0.02
    dropout: float = 0.05
    sensor_height: float = 1.8


#: The names of the simulator-only fields (``data.sim.*``).
KNOB_FIELDS: tuple[str, ...] = tuple(f.name for f in fields(SimKnobs))


@dataclass
class SimConfig(SimKnobs, FrameSpec):
    """Everything that defines a SimTown dataset: the frame spec and the simulator's knobs, flat;
    ``SimConfig(**flat_dict)`` and :meth:`from_parts` work. Checked on construction."""

    @classmethod
    def from_parts(
        cls, spec: FrameSpec | dict[str, Any], sim: dict[str, Any] | None = None
    ) -> SimConfig:
        """A config from a frame spec (``data.spec``) and the simulator knobs (``data.sim``)."""
        knobs = dict(sim or {})
        unknown = sorted(set(knobs) - set(KNOB_FIELDS))
        if unknown:
            raise ValueError(
                f"data.sim: unknown key(s) {', '.join(unknown)}; allowed: {', '.join(KNOB_FIELDS)}"
                " (the grid, sweeps, horizon and dt are data.spec.*)"
            )
        return cls(**asdict(frame_spec(spec)), **knobs)

    def __post_init__(self) -> None:
        if self.lidar_model != "custom":
            if self.lidar_model not in LIDAR_PRESETS:
                raise ValueError(
                    f"SimConfig: lidar_model={self.lidar_model!r}; allowed: custom, "
                    + ", ".join(sorted(LIDAR_PRESETS))
                )
            p = LIDAR_PRESETS[self.lidar_model]
            self.beams, self.fov_up, self.fov_down = p["beams"], p["fov_up"], p["fov_down"]
        try:
            self.ego_speed = tuple(float(v) for v in self.ego_speed)  # type: ignore[assignment]
        except TypeError as e:
            raise ValueError(f"SimConfig: ego_speed={self.ego_speed!r} must be [min, max]") from e
        self._check_spec("SimConfig")
        self.sweep_dt = float(self.sweep_dt)
        self._check_knobs()

    def _check_knobs(self) -> None:
        """Raise a ValueError naming the first knob out of range."""
        self._check_counts()
        self._check_probabilities()
        self._check_sensor()

    def _check_counts(self) -> None:
        """Counts are whole numbers, times whole multiples of the simulation step."""
        for name in ("frames_per_scene", "beams", "azimuth_steps"):
            v = getattr(self, name)
            if int(v) != v or v < 1:
                raise ValueError(f"SimConfig: {name}={v!r} must be a positive integer")
        for name in ("num_pedestrians", "num_parked_cars", "num_moving_cars"):
            v = getattr(self, name)
            if int(v) != v or v < 0:
                raise ValueError(f"SimConfig: {name}={v!r} must be a non-negative integer")
        for name in ("sweep_dt", "dt", "horizon", "frame_stride"):
            sim_steps(name, getattr(self, name))

    def _check_probabilities(self) -> None:
        """Rates are non-negative, probabilities in [0, 1], the ego speed range ordered."""
        if self.spawn_rate < 0:
            raise ValueError(f"SimConfig: spawn_rate={self.spawn_rate!r} must be >= 0")
        for name in ("crossing_prob", "standing_prob", "jaywalk_prob", "group_prob"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"SimConfig: {name}={v!r} must lie in [0, 1]")
        if not 0.0 <= self.ego_stop_prob <= 1.0:
            raise ValueError(f"SimConfig: ego_stop_prob={self.ego_stop_prob!r} must lie in [0, 1]")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"SimConfig: dropout={self.dropout!r} must lie in [0, 1)")
        if len(self.ego_speed) != 2 or not 0.0 <= self.ego_speed[0] <= self.ego_speed[1]:
            raise ValueError(
                f"SimConfig: ego_speed={self.ego_speed!r} must be [min, max] with 0 <= min <= max"
            )

    def _check_sensor(self) -> None:
        """The LiDAR's field of view, range, height and noise are physical."""
        if not -90.0 < self.fov_down < self.fov_up < 90.0:
            raise ValueError(
                f"SimConfig: fov_down={self.fov_down!r}, fov_up={self.fov_up!r} must satisfy "
                "-90 < fov_down < fov_up < 90 (degrees)"
            )
        for name in ("max_range", "sensor_height"):
            if getattr(self, name) <= 0:
                raise ValueError(f"SimConfig: {name}={getattr(self, name)!r} must be > 0")
        if self.range_noise < 0:
            raise ValueError(f"SimConfig: range_noise={self.range_noise!r} must be >= 0")

    @property
    def lidar(self) -> LidarSpec:
        """The sensor."""
        return LidarSpec(
            beams=int(self.beams),
            fov_up=self.fov_up,
            fov_down=self.fov_down,
            azimuth_steps=int(self.azimuth_steps),
            max_range=self.max_range,
            range_noise=self.range_noise,
            dropout=self.dropout,
            sensor_height=self.sensor_height,
            elevations=(
                LIDAR_PRESETS[self.lidar_model]["elevations"]
                if self.lidar_model != "custom"
                else None
            ),
        )


def sim_config_hash(cfg: SimConfig) -> str:
    """Short sha256 of the config (and generator version): a key for a cache folder."""
    return stable_hash({"config": asdict(cfg), "generator": GENERATOR_VERSION})
