"""Config checking: one clear message naming the key, the value and what is allowed.

The schema of every group that is instantiated (``_target_``) is the signature of its target, so a
config can never drift from the code it builds: unknown keys and wrong types are found before
anything runs. The top-level blocks (optim, detection, grid, actor_grid, metrics) and scalars are
the dataclasses of :mod:`pedpnp.runs.schema`, whose ``__post_init__`` checks their ranges. Range
checks of the groups live with the classes (constructors raise ``ValueError``) and are reported
the same way by ``pedpnp.train``; the few remaining rules (loss, trainer settings) are here.
"""

from __future__ import annotations

import contextlib
import dataclasses
import difflib
import inspect
import typing
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from hydra.utils import get_object
from omegaconf import DictConfig, ListConfig, OmegaConf

from pedpnp.runs.schema import BLOCKS, TOP_LEVEL, ConfigError, RunConfig, fail

__all__ = [
    "ConfigError",
    "check_config",
    "check_dataclass",
    "check_target",
    "metric_keys",
    "parameters",
]


def _fail(key: str, value: Any, allowed: str) -> None:
    fail(key, value, allowed)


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
    """``int``, ``int or null`` (for ``Optional[int]``), ``int or str``, ..."""
    origin = typing.get_origin(want)
    if origin is typing.Union or str(origin) == "<class 'types.UnionType'>":
        names = [_describe(a) for a in typing.get_args(want) if a is not type(None)]
        if type(None) in typing.get_args(want):
            names.append("null")
        return " or ".join(names)
    return getattr(want, "__name__", str(want)).replace("typing.", "")


def parameters(obj: Callable[..., Any]) -> tuple[dict[str, inspect.Parameter], dict[str, Any]]:
    """``(parameters, type hints)`` of a callable or a class's ``__init__``; a class whose
    ``__init__`` passes ``**kwargs`` on adds its base classes' (a wrapper of a Lightning logger
    takes the logger's keys). ``**kwargs`` is in the result only where the chain ends with it."""
    params: dict[str, inspect.Parameter] = {}
    hints: dict[str, Any] = {}
    for fn in [c.__init__ for c in obj.__mro__] if inspect.isclass(obj) else [obj]:
        try:
            sig = inspect.signature(fn)
        except (TypeError, ValueError):
            break
        with contextlib.suppress(Exception):
            hints = {**typing.get_type_hints(fn), **hints}
        for name, p in sig.parameters.items():
            if p.kind is not p.VAR_POSITIONAL:
                params.setdefault(name, p)
        if not any(p.kind is p.VAR_KEYWORD for p in sig.parameters.values()):
            params = {n: p for n, p in params.items() if p.kind is not p.VAR_KEYWORD}
            break
    return params, hints


def check_target(key: str, node: DictConfig, extra_ok: Sequence[str] = ()) -> None:
    """Keys and simple types of an instantiated node against its ``_target_``'s signature."""
    target = node.get("_target_")
    try:
        obj: Callable[..., Any] = get_object(target)
    except Exception:
        _fail(f"{key}._target_", target, "not an importable class or function")
    params, hints = parameters(obj)
    takes_kwargs = any(p.kind is p.VAR_KEYWORD for p in params.values())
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


def check_dataclass(key: str, node: DictConfig, cls: type, prefix: str | None = None) -> None:
    """Keys and simple types of ``node`` against a dataclass's fields (messages name
    ``<prefix><field>``; default prefix ``<key>.``)."""
    prefix = f"{key}." if prefix is None else prefix
    fields = {f.name: f for f in dataclasses.fields(cls)}
    hints = typing.get_type_hints(cls)
    for name in node:
        if name not in fields:
            _fail(
                f"{prefix}{name}", node[name], f"unknown key; allowed: {', '.join(sorted(fields))}"
            )
        value = node[name]
        if value is not None and not _type_ok(value, hints.get(name, Any)):
            _fail(f"{prefix}{name}", value, f"expected {_describe(hints[name])}")


def check_config(cfg: DictConfig, choices: Mapping[str, Any] | None = None) -> None:
    """Raise :class:`ConfigError` for the first problem found in a composed config.

    ``choices``: the config group options picked (default: ``cfg.hydra.runtime.choices``, else
    the running Hydra app's; none outside a Hydra run)."""
    check_environment()
    _check_top_level(cfg)
    check_block("", cfg, RunConfig, only_fields=True)
    for key, cls in BLOCKS.items():
        check_block(key, cfg.get(key), cls)
    _check_groups(cfg)
    _check_scheduler(cfg.get("scheduler"))
    if "spec" in cfg.data:
        from pedpnp.data.spec import FrameSpec

        check_dataclass("data.spec", cfg.data.spec, FrameSpec)
    if "sim" in cfg.data:
        from pedpnp.data.simtown import SimKnobs

        check_dataclass("data.sim", cfg.data.sim, SimKnobs)
    for name in cfg.data.get("voxel", {}):
        if name not in ("z_min", "z_max", "z_res"):
            _fail(
                f"data.voxel.{name}",
                cfg.data.voxel[name],
                "unknown key; allowed: z_min, z_max, z_res",
            )
    _check_run_scalars(cfg)
    _check_loss(cfg.loss)
    _check_data(cfg.data)
    _check_model(cfg.model, _choices(cfg) if choices is None else choices)
    _check_trainer(cfg.trainer)
    _check_optimized_metric(cfg)
    check_tracking_uri(cfg)


#: environment variables naming folders; set but empty, a config would resolve them to ""
PATH_VARIABLES = ("PEDPNP_MLFLOW_DIR", "PEDPNP_CACHE", "PEDPNP_NUSCENES_ROOT")


def check_environment() -> None:
    """Refuse a folder variable that is set but empty (``${oc.env:...}`` would put the MLflow
    store or the cache at the file-system root, or in the working folder unasked)."""
    import os

    for name in PATH_VARIABLES:
        if name in os.environ and not os.environ[name].strip():
            raise ConfigError(f"{name} = '': set but empty; unset it or name a folder")


def redact_uri(uri: str) -> str:
    """``uri`` with the password of its user-info (``scheme://user:password@host``) replaced by
    ``***``; other strings unchanged."""
    import re

    return re.sub(r"(://[^/@:\s]*):[^/@\s]*@", r"\1:***@", str(uri))


def check_tracking_uri(cfg: DictConfig) -> None:
    """Refuse a ``logger.tracking_uri`` that holds a password: pedpnp writes the URI into
    ``config.yaml``, the run record, the offline log and the log, so a password there would land
    on disk; MLflow reads the credentials from ``MLFLOW_TRACKING_USERNAME`` /
    ``MLFLOW_TRACKING_PASSWORD`` instead."""
    logger = cfg.get("logger") if isinstance(cfg, DictConfig) else None
    if not isinstance(logger, DictConfig) or "tracking_uri" not in logger:
        return
    try:
        uri = logger.tracking_uri
    except Exception:  # an interpolation only a running Hydra app resolves: the raw text
        uri = OmegaConf.to_container(logger, resolve=False)["tracking_uri"]
    if isinstance(uri, str) and redact_uri(uri) != uri:
        raise ConfigError(
            f"logger.tracking_uri = {redact_uri(uri)!r}: holds a password, which would be "
            "written to config.yaml, the run record and the logs; put the user in the URI or in "
            "MLFLOW_TRACKING_USERNAME and the password in MLFLOW_TRACKING_PASSWORD"
        )


def _choices(cfg: DictConfig) -> Mapping[str, Any]:
    """The picked config group options: ``cfg.hydra.runtime.choices`` or the Hydra app's."""
    node = OmegaConf.select(cfg, "hydra.runtime.choices", throw_on_resolution_failure=False)
    if node is not None:
        return OmegaConf.to_container(node, resolve=False)  # type: ignore[return-value]
    from hydra.core.hydra_config import HydraConfig

    if HydraConfig.initialized():
        return dict(HydraConfig.get().runtime.choices)
    return {}


#: ``seed_everything``'s range (numpy's).
SEED_MAX = 2**32 - 1


def _check_run_scalars(cfg: DictConfig) -> None:
    """``seed`` within numpy's range; ``experiment_name`` a non-empty name (MLflow refuses
    ``''``, which would otherwise read as an outage and send the run offline)."""
    seed = cfg.get("seed")
    if isinstance(seed, int) and not isinstance(seed, bool) and not 0 <= seed <= SEED_MAX:
        _fail("seed", seed, f"expected an int in [0, {SEED_MAX}]")
    name = cfg.get("experiment_name")
    if name is not None and (not isinstance(name, str) or not name.strip()):
        _fail("experiment_name", name, "expected a non-empty MLflow experiment name")


def _int_at_least(key: str, value: Any, low: int, allowed: str) -> None:
    """``value`` must be an int >= ``low`` (``None`` passes: the class's default)."""
    if value is None:
        return
    if not isinstance(value, int) or isinstance(value, bool) or value < low:
        _fail(key, value, allowed)


def _check_data(data: DictConfig) -> None:
    """Loader sizes: the data modules would only fail on them once data is generated."""
    _int_at_least("data.batch_size", data.get("batch_size"), 1, "expected an int >= 1")
    _int_at_least(
        "data.num_workers", data.get("num_workers"), 0, "expected an int >= 0 (0: main process)"
    )
    _int_at_least("data.generate_workers", data.get("generate_workers"), 1, "expected an int >= 1")
    cache = data.get("cache_dir")
    if isinstance(cache, str) and cache:
        from pathlib import Path

        probe = Path(cache)
        while not probe.exists() and probe != probe.parent:
            probe = probe.parent
        if probe.exists() and not probe.is_dir():
            _fail(
                "data.cache_dir",
                cache,
                f"{probe} is a file; allowed: a folder (created if missing)",
            )


#: The switches that define the SA-GNN ablations (``conf/model/{fcn,...,sagnn}.yaml``).
SWITCHES = ("coordconv", "actor_actor", "actor_scene", "scene_actor")


def _model_switches() -> dict[str, dict[str, Any]]:
    """``{option: {switch: value}}`` of every ``conf/model`` option that sets the switches."""
    from pedpnp.core.paths import CONF_DIR

    out: dict[str, dict[str, Any]] = {}
    for path in sorted((CONF_DIR / "model").glob("*.yaml")):
        node = OmegaConf.load(path)
        if isinstance(node, DictConfig) and any(k in node for k in SWITCHES):
            out[path.stem] = {k: node[k] for k in SWITCHES if k in node}
    return out


def _check_model(model: DictConfig, choices: Mapping[str, Any]) -> None:
    """Positive widths, and an ablation's defining switches as its option sets them (else the
    run trains another model under the option's name)."""
    for name in model:
        value = model[name]
        if str(name).endswith("_channels") and isinstance(value, int) and value < 1:
            _fail(f"model.{name}", value, "must be >= 1")
        if name == "scene_grad":  # set for every model at once, never per model
            _fail("model.scene_grad", value, "not a model key; use loss.scene_grad_to_actors")
    option = choices.get("model")
    known = _model_switches()
    if option not in known:
        return
    for switch, want in known[option].items():
        have = model.get(switch)
        if have != want:
            picked = {k: model.get(k) for k in SWITCHES}
            match = [o for o, s in known.items() if all(picked.get(k) == v for k, v in s.items())]
            hint = f"use model={match[0]}" if match else "no model option has these switches"
            _fail(
                f"model.{switch}",
                have,
                f"model={option} is defined by {switch}={want} (its runs are tagged {option}); "
                f"{hint}",
            )


def _num_steps(cfg: DictConfig) -> int:
    """Future steps T of the validation pass: the data spec's horizon / dt, else the grid's."""
    spec = cfg.data.get("spec") or {}
    src = spec if "horizon" in spec and "dt" in spec else cfg.grid
    return max(1, round(float(src["horizon"]) / float(src["dt"])))


def metric_keys(cfg: DictConfig) -> list[str]:
    """The ``val/<key>`` names the validation pass logs for ``cfg``'s settings: an empty
    :class:`~pedpnp.metrics.PnPMetrics` computed once (the keys do not depend on the data)."""
    import warnings

    from pedpnp.core.geometry import BEVGrid
    from pedpnp.metrics import PnPMetrics

    grid = BEVGrid(-1.0, 1.0, -1.0, 1.0, 0.5)
    m = cfg.metrics
    suite = PnPMetrics(
        _num_steps(cfg),
        grid,
        grid,
        match_radius=1.0,
        min_points=1,
        ap_thresholds=tuple(m.ap_thresholds),
        ap_bins=2,
        min_rmse_top_m=int(m.min_rmse_top_m),
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        values, _ = suite.compute(0.5, op_found=False, motion_at_op=True)
    return sorted(f"val/{k}" for k in values)


def _check_optimized_metric(cfg: DictConfig) -> None:
    """``optimized_metric`` must be a key the validation pass logs (else ModelCheckpoint and the
    sweep's return value fail after the first epoch)."""
    name = cfg.optimized_metric
    keys = metric_keys(cfg)
    if name in keys:
        return
    near = difflib.get_close_matches(str(name), keys, n=1)
    hint = f"did you mean {near[0]}? " if near else ""
    _fail(
        "optimized_metric",
        name,
        f"{hint}allowed: val/<key> for a key the validation pass logs (docs/metrics.md), e.g. "
        "val/scene_avg_map, val/motion_nll, val/det_ap_0.5",
    )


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
    _int_at_least(
        "trainer.max_epochs", t.get("max_epochs"), 1, "expected an int >= 1 (epochs to train)"
    )
    strategy = t.get("strategy", "auto")
    name = str(strategy.get("_target_", "")) if isinstance(strategy, DictConfig) else str(strategy)
    devices, nodes = t.get("devices", 1), int(t.get("num_nodes", 1))
    count = len(devices) if isinstance(devices, ListConfig) else devices
    if isinstance(count, int) and not isinstance(count, bool) and count != -1 and count < 1:
        _fail("trainer.devices", devices, "expected an int >= 1, -1 (all), auto or a list")
    if "ddp" not in name.lower():
        if isinstance(count, int) and count * nodes > 1:
            _fail(
                "trainer.devices",
                devices,
                "more than one process needs a DDP trainer: trainer=ddp_spawn "
                "trainer.accelerator=cpu (CPU processes) or trainer=ddp (CUDA GPUs); "
                "trainer=default runs one",
            )
        _check_gpu_visible(t)
        return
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
    _check_gpu_visible(t)


def _check_gpu_visible(t: DictConfig) -> None:
    """``trainer.accelerator=gpu`` (or ``cuda``) needs a CUDA GPU this process can see."""
    accelerator = str(t.get("accelerator", "auto"))
    if accelerator in ("gpu", "cuda"):
        import torch

        if not torch.cuda.is_available():
            _fail(
                "trainer.accelerator",
                accelerator,
                "no GPU is visible (torch.cuda.is_available() is False); allowed here: cpu, auto",
            )


def _check_top_level(cfg: DictConfig) -> None:
    for key in cfg:
        if key not in TOP_LEVEL and key != "hydra":
            _fail(
                str(key),
                cfg[key],
                f"unknown top-level key; allowed: {', '.join(sorted(TOP_LEVEL))}",
            )


def check_block(key: str, node: DictConfig | None, cls: type, only_fields: bool = False) -> None:
    """Keys, types and ranges of ``node`` against the dataclass ``cls``
    (:mod:`pedpnp.runs.schema`); ``only_fields``: ignore ``node``'s other keys (the top level)."""
    if node is None:
        _fail(
            key,
            node,
            f"missing; expected the keys {', '.join(f.name for f in dataclasses.fields(cls))}",
        )
    prefix = f"{key}." if key else ""
    fields = {f.name for f in dataclasses.fields(cls)}
    if only_fields:
        node = OmegaConf.masked_copy(node, [k for k in node if k in fields])
    check_dataclass(key, node, cls, prefix=prefix)
    missing = sorted(fields - set(node))
    if missing:
        _fail(f"{prefix}{missing[0]}", None, f"missing; {key or 'the top level'} needs it")
    cls(**OmegaConf.to_container(node, resolve=True))  # __post_init__: the ranges


def _check_groups(cfg: DictConfig) -> None:
    """Every group's node against its ``_target_``'s signature (``logger`` may be null)."""
    for group in ("data", "model", "backbone", "curriculum", "trainer", "logger"):
        node = cfg.get(group)
        if node is None and group == "logger":
            continue
        if node is None or "_target_" not in node:
            _fail(group, node, "missing its _target_ (pick an option of the config group)")
        check_target(group, node)
    for name, node in (cfg.get("callbacks") or {}).items():
        if node is not None:
            if "_target_" not in node:
                _fail(f"callbacks.{name}", node, "missing its _target_")
            check_target(f"callbacks.{name}", node)


def _check_scheduler(node: DictConfig | None) -> None:
    """``scheduler`` (``conf/scheduler/``): a known ``name`` and exactly its keys, in range."""
    from pedpnp.runs.schema import SCHEDULER_KEYS

    if node is None or "name" not in node:
        _fail("scheduler", node, "missing its name; allowed: scheduler=" + "|".join(SCHEDULER_KEYS))
    name = node.name
    if name not in SCHEDULER_KEYS:
        _fail("scheduler.name", name, "allowed: " + ", ".join(SCHEDULER_KEYS))
    allowed = ("name", *SCHEDULER_KEYS[name])
    for key in node:
        if key not in allowed:
            _fail(f"scheduler.{key}", node[key], f"unknown key of scheduler={name}; allowed: "
                  + ", ".join(allowed))  # fmt: skip
    for key in SCHEDULER_KEYS[name]:
        if key not in node:
            _fail(f"scheduler.{key}", None, f"missing; scheduler={name} needs it")
    if name == "cosine" and not 0 <= float(node.min_lr_ratio) <= 1:
        _fail("scheduler.min_lr_ratio", node.min_lr_ratio, "must lie in [0, 1]")
    if name == "onecycle" and not 0 < float(node.pct_start) < 1:
        _fail("scheduler.pct_start", node.pct_start, "must lie in (0, 1)")


#: the keys of the ``loss`` block
LOSS_KEYS = ("weights", "hard_negative_ratio", "reduction", "scene_grad_to_actors")


def _check_loss(loss: DictConfig) -> None:
    check_target("loss.weights", loss.weights)
    for name in loss:
        if name not in LOSS_KEYS:
            _fail(f"loss.{name}", loss[name], "unknown key; allowed: " + ", ".join(LOSS_KEYS))
    if loss.get("reduction", "mean") not in ("sum", "mean"):
        _fail("loss.reduction", loss.reduction, "allowed: sum (the paper's), mean")
    if loss.hard_negative_ratio <= 0:
        _fail("loss.hard_negative_ratio", loss.hard_negative_ratio, "must be > 0")
    grad = loss.get("scene_grad_to_actors", False)
    if not isinstance(grad, bool):
        _fail("loss.scene_grad_to_actors", grad, "allowed: true, false")
