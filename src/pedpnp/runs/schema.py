"""The typed top-level blocks of ``conf/config.yaml``: keys, types and allowed ranges.

Each block (``optim``, ``detection``, ``grid``, ``actor_grid``, ``metrics``) and the top-level
scalars (:class:`RunConfig`) is a dataclass whose fields are the block's keys, with their types;
``__post_init__`` checks the ranges and raises :class:`ConfigError` with one message naming the
key, the value and what is allowed. The values themselves live once, in ``conf/config.yaml`` (and
the ``scale`` option that resizes them): the fields have no defaults. The dataclasses are stored in
Hydra's ConfigStore (group ``schema``, :func:`register`) so a config may name them as schemas;
:func:`pedpnp.runs.config_check.check_config` checks a composed config against them.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any


class ConfigError(ValueError):
    """A config value that cannot work; the message names key, value and what is allowed."""


def fail(key: str, value: Any, allowed: str) -> None:
    """Raise :class:`ConfigError` as ``<key> = <value!r>: <allowed>``."""
    raise ConfigError(f"{key} = {value!r}: {allowed}")


def _positive(block: str, obj: Any, names: tuple[str, ...], unit: str = "") -> None:
    for name in names:
        if getattr(obj, name) <= 0:
            fail(f"{block}{name}", getattr(obj, name), f"must be > 0{unit}")


def _at_least_one(block: str, obj: Any, names: tuple[str, ...]) -> None:
    for name in names:
        if getattr(obj, name) < 1:
            fail(f"{block}{name}", getattr(obj, name), "must be >= 1")


#: The most BEV input cells a grid may have (4096 x 4096): the input tensors of a larger one do not
#: fit in memory (a 6400 x 6400 grid at scale=smoke ran out of it after 161 s).
MAX_GRID_CELLS = 4096 * 4096


def _one_of(key: str, value: Any, allowed: dict[str, str]) -> None:
    if value not in allowed:
        fail(key, value, "allowed: " + ", ".join(f"{k}{allowed[k]}" for k in allowed))


@dataclass
class RunConfig:
    """The top-level scalars (the groups and blocks are checked on their own)."""

    seed: int
    experiment_name: str
    optimized_metric: str
    optimized_mode: str
    match_radius: float
    resume: bool | str
    ckpt_every_n_steps: int
    nan_policy: str
    test: bool = True

    def __post_init__(self) -> None:
        if self.match_radius <= 0:
            fail("match_radius", self.match_radius, "must be > 0 metres")
        if self.ckpt_every_n_steps < 0:
            fail(
                "ckpt_every_n_steps",
                self.ckpt_every_n_steps,
                "expected an int >= 0 (0: after validation only)",
            )
        if isinstance(self.resume, str) and self.resume != "auto":
            fail(
                "resume",
                self.resume,
                "allowed: true (the newest run of this config), false, auto (this folder's run "
                "if it is this config's and code's and unfinished, else a new one: DVC's mode)",
            )
        _one_of("nan_policy", self.nan_policy, {"stop": "", "skip": ""})
        _one_of("optimized_mode", self.optimized_mode, {"min": "", "max": ""})


#: ``optim.name`` and ``scheduler.name`` (the options of ``conf/optim/`` and ``conf/scheduler/``;
#: :mod:`pedpnp.training.optim` builds them, a test keeps the lists equal) with each scheduler's
#: keys.
OPTIMIZER_NAMES = ("adam", "adamw")
SCHEDULER_KEYS = {"none": (), "cosine": ("min_lr_ratio",), "onecycle": ("pct_start",)}


@dataclass
class OptimConfig:
    """``optim`` (``conf/optim/``): the optimiser (:mod:`pedpnp.training.optim`)."""

    name: str
    lr: float
    weight_decay: float
    betas: list[float]

    def __post_init__(self) -> None:
        _one_of("optim.name", self.name, {k: "" for k in OPTIMIZER_NAMES})
        _positive("optim.", self, ("lr",))
        if not self.weight_decay >= 0:
            fail("optim.weight_decay", self.weight_decay, "must be >= 0")
        if len(self.betas) != 2 or not all(0 <= b < 1 for b in self.betas):
            fail("optim.betas", list(self.betas), "needs 2 values in [0, 1)")


@dataclass
class DetectionConfig:
    """``detection``: anchors, decoding and the operating point (:mod:`pedpnp.training.module`)."""

    pos_radius: float
    min_points: int
    score_threshold: float
    operating_point: str
    nms_radius: float
    pre_nms_top_k: int
    max_detections: int
    box_size: list[float]
    header_width: int

    def __post_init__(self) -> None:
        if not 0.0 <= self.score_threshold < 1.0:
            fail("detection.score_threshold", self.score_threshold, "must lie in [0, 1)")
        _positive("detection.", self, ("pos_radius", "nms_radius"), " metres")
        _at_least_one("detection.", self, ("max_detections", "pre_nms_top_k"))
        if len(self.box_size) != 2 or any(v <= 0 for v in self.box_size):
            fail(
                "detection.box_size",
                list(self.box_size),
                "needs 2 values [length, width], each > 0 metres",
            )
        _one_of(
            "detection.operating_point",
            self.operating_point,
            {
                "recall": " (cut at the validation recall point)",
                "fixed": " (keep every detection >= detection.score_threshold)",
            },
        )


@dataclass
class GridConfig:
    """``grid``: the BEV input grid, the LiDAR sweeps and the forecast horizon."""

    x_min: float
    x_max: float
    y_min: float
    y_max: float
    resolution: float
    z_min: float
    z_max: float
    z_res: float
    num_sweeps: int
    horizon: float
    dt: float

    def __post_init__(self) -> None:
        _positive("grid.", self, ("resolution", "z_res", "dt", "horizon"))
        for axis in ("x", "y"):
            extent = getattr(self, f"{axis}_max") - getattr(self, f"{axis}_min")
            cells = extent / self.resolution
            if abs(cells - round(cells)) > 1e-6 or round(cells) % 8:
                fail(
                    f"grid.{axis}_max - grid.{axis}_min",
                    extent,
                    f"must be a multiple of 8 cells of {self.resolution} m (the backbone "
                    "down-samples by 8 inside and 4 at its output)",
                )
        width = round((self.x_max - self.x_min) / self.resolution)
        height = round((self.y_max - self.y_min) / self.resolution)
        if width * height > MAX_GRID_CELLS:
            fail(
                "grid.resolution",
                self.resolution,
                f"gives {width} x {height} = {width * height:,} input cells; at most "
                f"4096 x 4096 = {MAX_GRID_CELLS:,} are allowed (coarser cells or a smaller extent)",
            )
        steps = self.horizon / self.dt
        if abs(steps - round(steps)) > 1e-6:
            fail("grid.horizon", self.horizon, f"must be a whole multiple of grid.dt = {self.dt}")
        _at_least_one("grid.", self, ("num_sweeps",))


@dataclass
class ActorGridConfig:
    """``actor_grid``: the per-actor grid the motion heads forecast on."""

    height: int
    width: int
    resolution: float
    offset_x: float

    def __post_init__(self) -> None:
        if self.height < 1 or self.width < 1 or self.resolution <= 0:
            fail(
                "actor_grid",
                dataclasses.asdict(self),
                "height, width >= 1 and resolution > 0 are required",
            )


@dataclass
class MetricsConfig:
    """``metrics``: what validation and test compute (:mod:`pedpnp.metrics`)."""

    ap_thresholds: list[float]
    recall_point: float
    calibration_bins: int
    ap_bins: int
    min_rmse_top_m: int
    figures_every_n_epochs: int
    num_panels: int
    dt: float
    coverage_threshold: float
    max_recall_min_prob: float
    occupancy_radius: float

    def __post_init__(self) -> None:
        if not 0.0 < self.recall_point < 1.0:
            fail("metrics.recall_point", self.recall_point, "must lie in (0, 1)")
        if not 0.0 <= self.coverage_threshold <= 1.0:  # NaN fails too
            fail("metrics.coverage_threshold", self.coverage_threshold, "must lie in [0, 1]")
        if not 0.0 < self.max_recall_min_prob <= 1.0:
            fail(
                "metrics.max_recall_min_prob",
                self.max_recall_min_prob,
                "must lie in (0, 1] (the probability an occupied cell needs to count towards "
                "scene_max_recall / agg_max_recall; default 0.01)",
            )
        if not self.occupancy_radius >= 0.0:
            fail(
                "metrics.occupancy_radius",
                self.occupancy_radius,
                "must be >= 0 metres (the occupancy target's disc radius: "
                "${data.occupancy_radius})",
            )
        if any(t <= 0 for t in self.ap_thresholds):
            fail("metrics.ap_thresholds", self.ap_thresholds, "every threshold must be > 0 m")
        _at_least_one("metrics.", self, ("calibration_bins", "min_rmse_top_m"))
        if self.ap_bins < 2:
            fail(
                "metrics.ap_bins", self.ap_bins, "must be >= 2 (scene-AP score bins; default 10000)"
            )


#: The typed blocks, by top-level key.
BLOCKS: dict[str, type] = {
    "optim": OptimConfig,
    "detection": DetectionConfig,
    "grid": GridConfig,
    "actor_grid": ActorGridConfig,
    "metrics": MetricsConfig,
}
#: The config groups of ``conf/`` that the composed config holds (checked by their ``_target_``).
GROUPS = (
    "paths",
    "data",
    "model",
    "backbone",
    "loss",
    "curriculum",
    "scheduler",
    "trainer",
    "callbacks",
    "logger",
)
#: Every key a composed training config may have at the top (besides ``hydra``).
TOP_LEVEL = frozenset({f.name for f in dataclasses.fields(RunConfig)} | set(BLOCKS) | set(GROUPS))


def register() -> None:
    """Store the dataclasses in Hydra's ConfigStore as ``schema/<block>`` (and ``schema/run``)."""
    from hydra.core.config_store import ConfigStore

    cs = ConfigStore.instance()
    cs.store(group="schema", name="run", node=RunConfig)
    for key, cls in BLOCKS.items():
        cs.store(group="schema", name=key, node=cls)


register()
