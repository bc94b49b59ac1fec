"""Config checking: one clear message naming the key, the value and what is allowed.

The schema of every group that is instantiated (``_target_``) is the signature of its target, so a
config can never drift from the code it builds: unknown keys and wrong types are found before
anything runs. Range checks live with the classes (``__post_init__`` / constructors raise
``ValueError``) and are reported the same way by ``pedpnp.train``; the few
cross-group rules (grid divisible by the backbone stride, recall point in (0, 1), ...) are here.
"""

from __future__ import annotations

import dataclasses
import inspect
import typing
from collections.abc import Callable, Sequence
from typing import Any

from hydra.utils import get_object
from omegaconf import DictConfig, ListConfig, OmegaConf


class ConfigError(ValueError):
    """A config value that cannot work; the message names key, value and what is allowed."""


TOP_LEVEL = {
    "data",
    "model",
    "backbone",
    "loss",
    "curriculum",
    "trainer",
    "logger",
    "seed",
    "experiment_name",
    "optimized_metric",
    "optimized_mode",
    "match_radius",
    "optim",
    "detection",
    "metrics",
    "grid",
    "actor_grid",
    "resume",
    "ckpt_every_n_steps",
    "nan_policy",
}
SECTIONS: dict[str, dict[str, type | tuple[type, ...]]] = {
    "optim": {"lr": float},
    "detection": {
        "pos_radius": float,
        "min_points": int,
        "score_threshold": float,
        "nms_radius": float,
        "pre_nms_top_k": int,
        "max_detections": int,
        "box_size": Sequence,
        "header_width": int,
        "operating_point": str,
    },
    "grid": {
        "x_min": float,
        "x_max": float,
        "y_min": float,
        "y_max": float,
        "resolution": float,
        "z_min": float,
        "z_max": float,
        "z_res": float,
        "num_sweeps": int,
        "horizon": float,
        "dt": float,
    },
    "actor_grid": {"height": int, "width": int, "resolution": float, "offset_x": float},
}


def _fail(key: str, value: Any, allowed: str) -> None:
    raise ConfigError(f"{key} = {value!r}: {allowed}")


def _type_ok(value: Any, want: Any) -> bool:
    """Loose check of a config value against an annotation (int accepted for float, lists for
    sequences); annotations it does not understand pass."""
    if want is Any or want is inspect.Parameter.empty:
        return True
    origin = typing.get_origin(want)
    if origin is typing.Union or str(origin) == "<class 'types.UnionType'>":
        return any(_type_ok(value, a) for a in typing.get_args(want))
    if want is type(None):
        return value is None
    if want is bool:
        return isinstance(value, bool)
    if want is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if want is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if want is str:
        return isinstance(value, str)
    seq_origins = (list, tuple, Sequence, typing.Sequence)
    if want in seq_origins or origin in seq_origins:
        return isinstance(value, (list, tuple, ListConfig))
    if want is dict or origin in (dict, typing.Mapping) or want is typing.Mapping:
        return isinstance(value, (dict, DictConfig))
    return True


def _describe(want: Any) -> str:
    return getattr(want, "__name__", str(want)).replace("typing.", "")


def check_target(key: str, node: DictConfig, extra_ok: Sequence[str] = ()) -> None:
    """Keys and simple types of an instantiated node against its ``_target_``'s signature."""
    target = node.get("_target_")
    try:
        obj: Callable[..., Any] = get_object(target)
    except Exception:
        _fail(f"{key}._target_", target, "not an importable class or function")
    sig = inspect.signature(obj)
    try:
        hints = typing.get_type_hints(obj.__init__ if inspect.isclass(obj) else obj)
    except Exception:
        hints = {}
    params = {n: p for n, p in sig.parameters.items() if p.kind is not p.VAR_POSITIONAL}
    takes_kwargs = any(p.kind is p.VAR_KEYWORD for p in sig.parameters.values())
    for name in node:
        if str(name).startswith("_") and str(name).endswith("_"):
            continue
        if name not in params and name not in extra_ok and not takes_kwargs:
            allowed = ", ".join(sorted(n for n in params if n not in ("self", "kwargs")))
            _fail(f"{key}.{name}", node[name], f"unknown key; {target} takes: {allowed}")
        if name in params:
            value = OmegaConf.select(node, str(name), throw_on_resolution_failure=False)
            want = hints.get(name, params[name].annotation)
            if value is not None and not _type_ok(value, want):
                _fail(f"{key}.{name}", value, f"expected {_describe(want)}")


def check_dataclass(key: str, node: DictConfig, cls: type) -> None:
    """Keys and simple types of ``node`` against a dataclass's fields."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    hints = typing.get_type_hints(cls)
    for name in node:
        if name not in fields:
            _fail(f"{key}.{name}", node[name], f"unknown key; allowed: {', '.join(sorted(fields))}")
        value = node[name]
        if value is not None and not _type_ok(value, hints.get(name, Any)):
            _fail(f"{key}.{name}", value, f"expected {_describe(hints[name])}")


def check_config(cfg: DictConfig) -> None:
    """Raise :class:`ConfigError` for the first problem found in a composed config."""
    for key in cfg:
        if key not in TOP_LEVEL and key != "hydra":
            _fail(
                str(key),
                cfg[key],
                f"unknown top-level key; allowed: {', '.join(sorted(TOP_LEVEL))}",
            )
    for section, schema in SECTIONS.items():
        node = cfg.get(section)
        if node is None:
            continue
        for name in node:
            if name not in schema:
                _fail(f"{section}.{name}", node[name], f"unknown key; allowed: {', '.join(schema)}")
            value = node[name]
            if not _type_ok(value, schema[name]):
                _fail(f"{section}.{name}", value, f"expected {_describe(schema[name])}")
    for group in ("data", "model", "backbone", "curriculum", "trainer", "logger"):
        node = cfg.get(group)
        if node is None or "_target_" not in node:
            _fail(group, node, "missing its _target_ (pick an option of the config group)")
        check_target(group, node)
    if "sim" in cfg.data:
        from pedpnp.data.simtown import SimConfig

        check_dataclass("data.sim", cfg.data.sim, SimConfig)
    for name in cfg.data.get("voxel", {}):
        if name not in ("z_min", "z_max", "z_res"):
            _fail(
                f"data.voxel.{name}",
                cfg.data.voxel[name],
                "unknown key; allowed: z_min, z_max, z_res",
            )
    check_target("loss.weights", cfg.loss.weights)
    for name in cfg.loss:
        if name not in ("weights", "hard_negative_ratio", "reduction"):
            _fail(
                f"loss.{name}",
                cfg.loss[name],
                "unknown key; allowed: weights, hard_negative_ratio, reduction",
            )
    if cfg.loss.get("reduction", "mean") not in ("sum", "mean"):
        _fail("loss.reduction", cfg.loss.reduction, "allowed: sum (the paper's), mean")
    if cfg.detection.get("operating_point", "recall") not in ("recall", "fixed"):
        _fail(
            "detection.operating_point",
            cfg.detection.operating_point,
            "allowed: recall (cut at the validation recall point), fixed (keep every detection "
            ">= detection.score_threshold)",
        )
    _check_ranges(cfg)
    _check_trainer(cfg.trainer)


# What the network may run in: the outputs are float32 either way (pedpnp.core.amp). Pure
# half-precision weights (bf16-true, 16-true) and float64 are not supported by the heads.
PRECISIONS = ("32-true", "32", 32, "bf16-mixed", "16-mixed")


def _check_trainer(t: DictConfig) -> None:
    """Precision, and multi-process settings that cannot work (``trainer=ddp`` / ``ddp_spawn``)."""
    import os

    precision = t.get("precision", "32-true")
    if precision not in PRECISIONS:
        _fail(
            "trainer.precision",
            precision,
            "allowed: 32-true (default), bf16-mixed (autocast: measured in README, Performance), "
            "16-mixed (CUDA autocast, untested)",
        )
    strategy = t.get("strategy", "auto")
    name = str(strategy.get("_target_", "")) if isinstance(strategy, DictConfig) else str(strategy)
    if "ddp" not in name.lower():
        return
    devices, nodes = t.get("devices", 1), int(t.get("num_nodes", 1))
    count = len(devices) if isinstance(devices, ListConfig) else devices
    if isinstance(count, int) and count > 0 and count * nodes < 2:
        _fail(
            "trainer.devices",
            devices,
            "DDP needs at least 2 processes (devices x num_nodes); use trainer=default for one",
        )
    spawn = "spawn" in name.lower()
    if not spawn and str(t.get("accelerator", "auto")) in ("gpu", "cuda"):
        import torch

        have = torch.cuda.device_count()
        if isinstance(count, int) and have < count:
            _fail(
                "trainer.devices",
                devices,
                f"trainer=ddp needs {count} CUDA GPUs per node, this machine has {have}; for "
                "processes on CPU use trainer=ddp_spawn trainer.accelerator=cpu",
            )
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    multirun = HydraConfig.initialized() and HydraConfig.get().mode == RunMode.MULTIRUN
    if not spawn and multirun and "SLURM_NTASKS" not in os.environ:
        _fail(
            "trainer.strategy",
            name,
            "trainer=ddp re-launches the command per rank, which a local multirun cannot do; "
            "use hydra/launcher=slurm_ddp (one SLURM task per device) or trainer=ddp_spawn",
        )


def _check_ranges(cfg: DictConfig) -> None:
    g = cfg.grid
    for name in ("resolution", "z_res", "dt", "horizon"):
        if g[name] <= 0:
            _fail(f"grid.{name}", g[name], "must be > 0")
    for axis in ("x", "y"):
        cells = (g[f"{axis}_max"] - g[f"{axis}_min"]) / g.resolution
        if abs(cells - round(cells)) > 1e-6 or round(cells) % 8:
            _fail(
                f"grid.{axis}_max - grid.{axis}_min",
                g[f"{axis}_max"] - g[f"{axis}_min"],
                f"must be a multiple of 8 cells of {g.resolution} m (the backbone down-samples "
                "by 8 inside and 4 at its output)",
            )
    steps = g.horizon / g.dt
    if abs(steps - round(steps)) > 1e-6:
        _fail("grid.horizon", g.horizon, f"must be a whole multiple of grid.dt = {g.dt}")
    if g.num_sweeps < 1:
        _fail("grid.num_sweeps", g.num_sweeps, "must be >= 1")
    a = cfg.actor_grid
    if a.height < 1 or a.width < 1 or a.resolution <= 0:
        _fail("actor_grid", dict(a), "height, width >= 1 and resolution > 0 are required")
    if cfg.optim.lr <= 0:
        _fail("optim.lr", cfg.optim.lr, "must be > 0")
    if cfg.match_radius <= 0:
        _fail("match_radius", cfg.match_radius, "must be > 0 metres")
    if not isinstance(cfg.get("resume", False), bool):
        _fail("resume", cfg.resume, "expected bool (true: continue the newest run of this config)")
    every = cfg.get("ckpt_every_n_steps", 0)
    if not isinstance(every, int) or isinstance(every, bool) or every < 0:
        _fail("ckpt_every_n_steps", every, "expected an int >= 0 (0: after validation only)")
    if cfg.get("nan_policy", "stop") not in ("stop", "skip"):
        _fail("nan_policy", cfg.nan_policy, "allowed: stop, skip")
    if cfg.optimized_mode not in ("min", "max"):
        _fail("optimized_mode", cfg.optimized_mode, "allowed: min, max")
    d = cfg.detection
    if not 0.0 <= d.score_threshold < 1.0:
        _fail("detection.score_threshold", d.score_threshold, "must lie in [0, 1)")
    for name in ("pos_radius", "nms_radius"):
        if d[name] <= 0:
            _fail(f"detection.{name}", d[name], "must be > 0 metres")
    for name in ("max_detections", "pre_nms_top_k"):
        if d[name] < 1:
            _fail(f"detection.{name}", d[name], "must be >= 1")
    if cfg.loss.hard_negative_ratio <= 0:
        _fail("loss.hard_negative_ratio", cfg.loss.hard_negative_ratio, "must be > 0")
    m = cfg.get("metrics") or {}
    rp = m.get("recall_point")
    if rp is not None and not 0.0 < rp < 1.0:
        _fail("metrics.recall_point", rp, "must lie in (0, 1)")
    for t in m.get("ap_thresholds", []):
        if t <= 0:
            _fail("metrics.ap_thresholds", list(m.ap_thresholds), "every threshold must be > 0 m")
