"""``python -m pedpnp.evaluate ckpt=<checkpoint path or MLflow run id> [data=... scale=...]``.

Runs the test split through :class:`~pedpnp.training.module.PnPModule`'s evaluation and writes, into
``out_dir`` (default: the Hydra output dir ``outputs/evaluate/<time>/``):

* ``metrics.json``: one flat object that the tables stage reads: the meta fields, then every
  scalar of :class:`~pedpnp.metrics.suite.PnPMetrics` (definitions and the key-by-key schema:
  ``docs/metrics.md``);
* ``curves.npz``: the PR and reliability curves behind the figures (:func:`write_curves`);
* ``bootstrap.npz``: the ``metrics.json`` scalars (per-step keys left out) on
  ``bootstrap.replicates`` resamples of the test scenes drawn with ``bootstrap.seed``
  (:mod:`pedpnp.metrics.bootstrap`; ``bootstrap.replicates=0``: not written). The tables' 95 %
  intervals over test scenes come from it;
* ``figures/``: ``pr_scene.png`` and ``pr_agg.png`` (precision-recall per future step of the scene
  occupancy and of the aggregated actor forecasts), ``reliability.png``,
  ``recall_vs_threshold.png`` and ``bev_00.png`` ... (qualitative BEV panels, see
  :func:`pedpnp.viz.plots.bev_panel`).

The files are written into ``out_dir/.partial/`` and moved into ``out_dir`` once all are
written, ``metrics.json`` last (:func:`pedpnp.core.results.publish`): an interrupted evaluation
leaves the folder's earlier result set as it was, never a ``metrics.json`` beside files of
another run.

With a run id, the run's checkpoint (``ckpt_select=best|last``) and its ``config.yaml`` are
fetched from MLflow, metrics are logged to that run as ``eval/<key>`` and the files as artifacts
under ``evaluation/``. With a path, a new MLflow run named ``evaluate`` receives the metrics and files
(``log_mlflow=false`` turns MLflow off).

The network comes from the checkpoint alone (``PnPModule.load_from_checkpoint``: its saved
hyper-parameters give backbone, head, grids, ``detection.header_width`` and the training ``seed``,
with which every test batch is reseeded as in the training run's own test, so a sampling head,
STGAT, scores the same in both). The data, the detection decoding and operating point
(``detection.*`` but ``header_width``), ``match_radius`` and ``metrics.*`` are this command's
config; a checkpoint whose input grid, steps or channels differ from the data's is refused, naming
both values. A checkpoint written before hyper-parameters were saved is upgraded on the fly
(:func:`pedpnp.training.checkpoint.upgrade_checkpoint`) from the run's ``config.yaml``, looked for
beside it and one folder up (the Hydra output dir of ``pedpnp.train`` holds ``model.ckpt`` and
``checkpoints/``).

Operating point: the threshold is the checkpoint's buffer ``net.op_threshold``, found on the
validation split by training. A checkpoint without it (written before the buffer existed) gets one
validation pass here first, which finds it the same way.

Command line: ``ckpt=<path>`` takes any path, Lightning's ``epoch=5-step=348.ckpt`` included (the
entry point quotes the value for Hydra's override parser, :func:`quote_ckpt_arg`). Exit status: 4
and one line on stderr for a bad data file (:mod:`pedpnp.cli._errors`).
"""

from __future__ import annotations

import contextlib
import io
import logging
import math
import re
import sys
import tempfile
from pathlib import Path
from typing import Any

import hydra
import lightning as L
import torch
from hydra.core.hydra_config import HydraConfig
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

from pedpnp.cli._errors import Stopped, data_errors_exit, exit_config_error, stop_signals
from pedpnp.core.checkpoint_file import (
    CorruptCheckpointError,
    UnsafeCheckpointError,
    load_checkpoint,
    seal,
)
from pedpnp.core.paths import CONF_DIR
from pedpnp.core.results import (
    headline,
    publish,
    staging,
    write_bootstrap,
    write_curves,
    write_metrics,
)
from pedpnp.data.cache import DataFileError
from pedpnp.training.callbacks import FigureLogger, SceneStateRecorder, StepSeeds
from pedpnp.training.checkpoint import HPARAMS_KEY, is_legacy, upgrade_state
from pedpnp.training.module import PnPModule, metrics_meta
from pedpnp.viz.plots import evaluation_figures, save_figures

log = logging.getLogger(__name__)


#: MLflow's error codes for a run id that names no run (or is not one).
NO_SUCH_RUN = ("RESOURCE_DOES_NOT_EXIST", "INVALID_PARAMETER_VALUE")


class StoreUnreachableError(RuntimeError):
    """``ckpt=<run id>`` and the MLflow store cannot be read (locked, corrupt, down)."""


class EvaluateConfigError(ValueError):
    """A ``ckpt=`` that names no checkpoint, or a checkpoint that does not fit the configured
    data: exit status 2 and one ``config error:`` line."""


#: ``detection`` keys that are architecture: always the checkpoint's
ARCHITECTURE_DETECTION_KEYS = ("header_width",)


def _client(cfg: DictConfig) -> Any:
    from pedpnp.core.mlflow_store import open_client

    return open_client(cfg.logger.tracking_uri)


def _walk(client: Any, run_id: str, path: str | None = None) -> list[str]:
    out: list[str] = []
    for f in client.list_artifacts(run_id, path):
        out += _walk(client, run_id, f.path) if f.is_dir else [f.path]
    return out


def resolve_checkpoint(cfg: DictConfig, work: Path) -> tuple[Path, str | None, Path | None]:
    """``(checkpoint file, run id or None, training config.yaml or None)`` for ``cfg.ckpt``."""
    ckpt = str(cfg.ckpt)
    path = Path(ckpt)
    if path.is_file():
        # run_dir/model.ckpt (train's copy) or run_dir/checkpoints/<name>.ckpt
        here = path.resolve().parent
        found = [d / "config.yaml" for d in (here, here.parent) if (d / "config.yaml").is_file()]
        return path, None, found[0] if found else None
    if path.suffix == ".ckpt" or "/" in ckpt:
        raise EvaluateConfigError(
            f"ckpt = {ckpt!r}: no such file; allowed: a checkpoint file or an MLflow run id"
        )
    import mlflow

    from pedpnp.runs.logger import store_errors

    try:
        client = _client(cfg)
        client.get_run(ckpt)
    except Exception as err:  # MLflow raises its own exception types
        unknown = getattr(err, "error_code", None) in NO_SUCH_RUN
        if not unknown and isinstance(err, store_errors()):
            first = (str(err).splitlines() or [""])[0][:200]
            raise StoreUnreachableError(
                f"ckpt = {ckpt!r} is no file, and the MLflow store at {cfg.logger.tracking_uri} "
                f"cannot be searched for a run of that id ({type(err).__name__}: {first}); pass "
                "the run's checkpoint file (e.g. <out>/model.ckpt), or retry when the store is "
                "reachable"
            ) from err
        raise EvaluateConfigError(
            f"ckpt = {ckpt!r}: neither a checkpoint file nor a run id in "
            f"{cfg.logger.tracking_uri}; allowed: a checkpoint file or an MLflow run id"
        ) from err
    files = _walk(client, ckpt)
    ckpts = sorted(f for f in files if f.endswith(".ckpt"))
    if not ckpts:
        raise EvaluateConfigError(
            f"ckpt = {ckpt!r}: MLflow run {ckpt} has no .ckpt artifact; pass the checkpoint "
            "file of its output folder (e.g. <out>/model.ckpt) instead"
        )
    last = [f for f in ckpts if Path(f).name == "last.ckpt"]
    best = [f for f in ckpts if Path(f).name != "last.ckpt"]
    chosen = (last or best)[0] if cfg.ckpt_select == "last" else (best or last)[-1]
    uri = cfg.logger.tracking_uri
    local = mlflow.artifacts.download_artifacts(
        run_id=ckpt, artifact_path=chosen, dst_path=str(work), tracking_uri=uri
    )
    train_cfg = None
    if "config.yaml" in files:
        train_cfg = Path(
            mlflow.artifacts.download_artifacts(
                run_id=ckpt, artifact_path="config.yaml", dst_path=str(work), tracking_uri=uri
            )
        )
    log.info("run %s: evaluating artifact %s", ckpt, chosen)
    return Path(local), ckpt, train_cfg


def missing_module_arguments(hparams: Any) -> list[str]:
    """The arguments :class:`PnPModule` needs that ``hparams`` (a checkpoint's hyper-parameters)
    lacks, sorted; all of them when it is no mapping."""
    import inspect

    required = [
        name
        for name, p in inspect.signature(PnPModule.__init__).parameters.items()
        if name != "self"
        and p.default is inspect.Parameter.empty
        and p.kind is inspect.Parameter.POSITIONAL_OR_KEYWORD
    ]
    have = hparams.keys() if hasattr(hparams, "keys") else ()
    return sorted(set(required) - set(have))


def current_checkpoint(ckpt_path: Path, train_cfg: Path | None) -> tuple[bytes, dict[str, Any]]:
    """``(checkpoint bytes, hyper-parameters)`` of ``ckpt_path``, or for a legacy checkpoint of its
    upgrade made with the training run's ``train_cfg`` (see :mod:`pedpnp.training.checkpoint`).

    The file is read once, weights only and its content hash verified
    (:func:`pedpnp.core.checkpoint_file.load_checkpoint`); the same bytes then build the module,
    so what was checked is what loads. A pickle that needs more than weights is a config error
    (exit 2), a damaged file a data error (exit 4); both name the file."""
    try:
        data = ckpt_path.read_bytes()
        checkpoint = load_checkpoint(data, name=str(ckpt_path))
    except UnsafeCheckpointError as err:
        raise EvaluateConfigError(str(err)) from err
    except CorruptCheckpointError as err:
        raise DataFileError(str(err)) from err
    except Exception as err:  # truncated, not a torch file, unreadable
        text = " ".join(str(err).split())[:300]
        raise DataFileError(
            f"{ckpt_path}: not a readable checkpoint ({type(err).__name__}: {text}); pass a "
            "checkpoint written by pedpnp.train (<out>/model.ckpt or <out>/checkpoints/*.ckpt)"
        ) from err
    if not isinstance(checkpoint, dict) or "state_dict" not in checkpoint:
        raise DataFileError(f"{ckpt_path}: not a Lightning checkpoint (no state_dict)")
    if not is_legacy(checkpoint):
        hparams = checkpoint[HPARAMS_KEY]
        lacking = missing_module_arguments(hparams)
        if lacking:
            raise DataFileError(
                f"{ckpt_path}: not a pedpnp checkpoint: its hyper-parameters lack "
                f"{', '.join(lacking)} (another model's or another version's); pass a checkpoint "
                "written by pedpnp.train (<out>/model.ckpt or <out>/checkpoints/*.ckpt)"
            )
        return data, hparams
    if train_cfg is None:
        raise EvaluateConfigError(
            f"{ckpt_path} is a legacy checkpoint (no hyper-parameters) and no training "
            "config.yaml was found beside it or one folder up to upgrade it; allowed: the "
            "training run's config.yaml (or .hydra/config.yaml) beside the checkpoint"
        )
    upgraded = seal(upgrade_state(checkpoint, OmegaConf.load(train_cfg)))
    buffer = io.BytesIO()
    torch.save(upgraded, buffer)
    log.info("evaluate: upgraded legacy checkpoint %s with %s", ckpt_path, train_cfg)
    return buffer.getvalue(), upgraded[HPARAMS_KEY]


def evaluation_overrides(cfg: DictConfig, hparams: dict[str, Any]) -> dict[str, Any]:
    """The module arguments this command's config sets over the checkpoint's: the detection
    decoding and operating point, ``match_radius`` and ``metrics`` (differences are logged)."""
    mine = OmegaConf.to_container(cfg.detection, resolve=True)
    detection = dict(hparams["detection"])
    detection.update({k: v for k, v in mine.items() if k not in ARCHITECTURE_DETECTION_KEYS})
    out = {
        "detection": detection,
        "match_radius": float(cfg.match_radius),
        "metrics": OmegaConf.to_container(cfg.metrics, resolve=True),
    }
    for key in ("match_radius", "metrics"):
        if hparams.get(key) != out[key]:
            log.info("evaluate: %s from this config, not the checkpoint's", key)
    changed = sorted(k for k in detection if hparams["detection"].get(k) != detection[k])
    if changed:
        log.info("evaluate: detection.%s from this config", ", detection.".join(changed))
    return out


def check_fits(module: PnPModule, datamodule: Any) -> None:
    """Raise ``ValueError`` naming every input property where checkpoint and data disagree."""
    net = module.net
    pairs = {
        "input grid": (net.input_grid, datamodule.input_grid),
        "scene grid": (net.scene_grid, datamodule.scene_grid),
        "number of future steps": (net.num_steps, datamodule.num_steps),
        "LiDAR channels": (net.lidar_channels, datamodule.voxelizer.channels),
        "map channels": (net.map_channels, datamodule.map_channels),
    }
    bad = [f"{name}: checkpoint {a}, data {b}" for name, (a, b) in pairs.items() if a != b]
    if bad:
        raise EvaluateConfigError(
            "evaluate: the checkpoint does not fit the configured data ("
            + "; ".join(bad)
            + "); pass the training run's data overrides (e.g. scale=smoke)"
        )


def log_to_mlflow(cfg: DictConfig, run_id: str | None, out_dir: Path, scalars: dict) -> str:
    """Log ``eval/<key>`` metrics and ``out_dir`` as artifacts ``evaluation/``; returns the run."""
    import mlflow
    from mlflow.entities import Metric

    from pedpnp.runs.sweep import ensure_experiment

    client = _client(cfg)
    new_run = run_id is None
    if new_run:
        uri = cfg.logger.tracking_uri
        exp_id = ensure_experiment(uri, cfg.experiment_name, cfg.logger.artifact_location)
        run_id = client.create_run(
            exp_id, run_name="evaluate", tags={"pedpnp.ckpt": str(cfg.ckpt)}
        ).info.run_id
    now = mlflow.utils.time.get_current_time_millis()
    metrics = [
        Metric(f"eval/{k}", float(v), now, 0) for k, v in scalars.items() if math.isfinite(v)
    ]
    try:
        for i in range(0, len(metrics), 500):
            client.log_batch(run_id, metrics=metrics[i : i + 500])
        client.log_artifacts(run_id, str(out_dir), "evaluation")
    except BaseException as err:  # a stop signal or a store error mid-upload: not left RUNNING
        if new_run:
            status = "KILLED" if isinstance(err, Stopped | KeyboardInterrupt) else "FAILED"
            with contextlib.suppress(Exception):
                client.set_terminated(run_id, status=status)
        raise
    if new_run:
        client.set_terminated(run_id)
    return run_id


def load_for_evaluation(cfg: DictConfig) -> tuple[PnPModule, Any, Path, str | None]:
    """``(module, datamodule, checkpoint file, run id or None)`` for ``cfg.ckpt``: the network as
    trained (its seed and operating point), the data as ``cfg.data`` says, checked to fit."""
    with tempfile.TemporaryDirectory() as tmp:
        ckpt_path, run_id, train_cfg = resolve_checkpoint(cfg, Path(tmp))
        data, hparams = current_checkpoint(ckpt_path, train_cfg)
        module = PnPModule.load_from_checkpoint(
            io.BytesIO(data),
            map_location="cpu",
            weights_only=True,
            **evaluation_overrides(cfg, hparams),
        )
    datamodule = instantiate(cfg.data)
    if hasattr(datamodule, "seed"):  # as pedpnp.train built it
        datamodule.seed = module.seed
    check_fits(module, datamodule)
    return module, datamodule, ckpt_path, run_id


def evaluate(cfg: DictConfig) -> dict[str, Any]:
    """Evaluate ``cfg.ckpt`` on the test split; returns the ``metrics.json`` content."""
    out_dir = Path(cfg.out_dir) if cfg.out_dir else Path(HydraConfig.get().runtime.output_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    module, datamodule, ckpt_path, run_id = load_for_evaluation(cfg)
    needs_op = module.op_missing and module.operating_point == "recall"
    panels = FigureLogger(every_n_epochs=-1, num_panels=int(cfg.num_panels), test=True)
    replicates = int(cfg.bootstrap.replicates)
    recorder = SceneStateRecorder(datamodule) if replicates > 0 else None
    trainer = L.Trainer(
        accelerator=cfg.trainer.get("accelerator", "auto"),
        devices=1,
        logger=False,
        # the training seed; the recorder after the panels, which read nothing it changes
        callbacks=[StepSeeds(module.seed), panels, *([recorder] if recorder else [])],
        deterministic=cfg.trainer.get("deterministic", "warn"),
        precision=cfg.trainer.get("precision", "32-true"),  # not adopted: fp32 unless asked
        enable_checkpointing=False,
        enable_progress_bar=bool(cfg.trainer.get("enable_progress_bar", True)),
    )
    if needs_op:
        log.warning(
            "evaluate: %s holds no operating point; one validation pass finds it", ckpt_path
        )
        trainer.validate(module, datamodule=datamodule, verbose=False)
    log.info("evaluate: operating point %.4f (op_found %d)", module.operating_threshold(),
             int(not module.op_threshold.isnan()))  # fmt: skip
    trainer.test(module, datamodule=datamodule, verbose=False)
    result = panels.result(module, "test")
    meta = metrics_meta(module, str(cfg.ckpt), run_id, num_frames=len(datamodule.load("test")))
    stage = staging(out_dir)  # the set appears in out_dir only once complete
    written = write_metrics(stage / "metrics.json", meta, result["scalars"])
    write_curves(stage / "curves.npz", result["curves"])
    paths = save_figures(evaluation_figures(result, dt=meta["dt"]), stage / "figures")
    if recorder is not None and recorder.states is not None:
        write_scene_bootstrap(cfg, module, datamodule, recorder, result["scalars"], stage)
    publish(stage)
    for line in headline(result["scalars"]):
        log.info("test: %s", line)
    log.info("wrote %s (every metric, docs/metrics.md) and %d figures to %s",
             out_dir / "metrics.json", len(paths), out_dir / "figures")  # fmt: skip
    if cfg.log_mlflow:
        log_or_warn(cfg, run_id, out_dir, result["scalars"])
    return written


#: per-step keys: left out of ``bootstrap.npz`` (the tables read none of them)
_PER_STEP = re.compile(r"_step\d+$")


def write_scene_bootstrap(
    cfg: DictConfig,
    module: PnPModule,
    datamodule: Any,
    recorder: SceneStateRecorder,
    scalars: dict[str, float],
    out_dir: Path,
) -> None:
    """``bootstrap.npz``: the scalars but the per-step ones, recomputed on
    ``cfg.bootstrap.replicates`` resamples of the recorded test scenes."""
    states = recorder.states
    assert states is not None
    keys = [k for k in scalars if not _PER_STEP.search(k)]
    num, seed = int(cfg.bootstrap.replicates), int(cfg.bootstrap.seed)
    values = states.replicates(
        lambda: module.summary("test", curves=False)[0],
        keys,
        num,
        seed,
        progress=bool(cfg.trainer.get("enable_progress_bar", True)),
    )
    names = datamodule.load("test").scene_names
    scenes = [names[i] for i in states.scene_ids]
    write_bootstrap(out_dir / "bootstrap.npz", keys, values, scenes, seed)
    log.info("bootstrap.npz: %d keys on %d resamples of %d test scenes (seed %d)",
             len(keys), num, len(scenes), seed)  # fmt: skip


def log_or_warn(cfg: DictConfig, run_id: str | None, out_dir: Path, scalars: dict) -> str | None:
    """:func:`log_to_mlflow`; when the store is unreachable, locked or corrupt, one warning
    instead (the evaluation's files are written already and stay the result); returns the run."""
    from pedpnp.runs.logger import store_errors

    try:
        rid = log_to_mlflow(cfg, run_id, out_dir, scalars)
    except store_errors() as err:
        text = " ".join(str(err).split())[:300]
        log.warning(
            "evaluate: MLflow unreachable at %s (%s: %s); not logged to MLflow; the evaluation "
            "is in %s",
            cfg.logger.tracking_uri,
            type(err).__name__,
            text,
            out_dir,
        )
        return None
    log.info("logged to MLflow run %s", rid)
    return rid


def hydra_quote(value: str) -> str:
    """``value`` as a single-quoted Hydra override value that parses back to ``value`` (a
    backslash is literal unless it precedes a quote or ends the string)."""
    body = re.sub(r"(\\*)'", lambda m: m.group(1) * 2 + "\\'", value)
    body = re.sub(r"(\\+)$", lambda m: m.group(1) * 2, body)
    return f"'{body}'"


def quote_ckpt_arg(argv: list[str]) -> list[str]:
    """``ckpt=<path>`` items of ``argv`` with the path quoted for Hydra (a path may hold ``=``, as
    Lightning's ``epoch=5-step=348.ckpt`` does); already quoted values are left alone."""
    out = []
    for arg in argv:
        key, eq, value = arg.partition("=")
        if eq and key.lstrip("+") == "ckpt" and value and value[0] not in "'\"":
            arg = f"{key}={hydra_quote(value)}"
        out.append(arg)
    return out


@hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name="evaluate")
def _main(cfg: DictConfig) -> None:
    """Exit statuses: 2 a config error (no ``ckpt=``, one that names no checkpoint, a checkpoint
    that does not fit the data), 4 a bad data or checkpoint file, 143 / 129 / 130 SIGTERM /
    SIGHUP / Ctrl-C (one line; ``out_dir`` keeps its earlier result set), 1 anything else (one
    paragraph; the traceback in the log file)."""
    out = cfg.out_dir or HydraConfig.get().runtime.output_dir
    run_checkpoint_command(
        cfg, evaluate, "evaluate", f"nothing new was published into {out} (rerun the same command)"
    )


def run_checkpoint_command(cfg: DictConfig, task: Any, what: str, after: str) -> None:
    """Run ``task(cfg)`` for a command that reads ``cfg.ckpt`` under the exit contract: a missing
    ``ckpt``, a bad environment or tracking URI and an :class:`EvaluateConfigError` exit 2, a bad
    file 4 (:func:`data_errors_exit`), a stop signal ``128 + signum`` with ``<SIGNAL>: stopped
    <what>; <after>`` (:func:`stop_signals`), anything else 1 with one paragraph."""
    from pedpnp.cli.train import _exit_failed
    from pedpnp.runs.config_check import ConfigError, check_environment, check_tracking_uri

    if OmegaConf.is_missing(cfg, "ckpt"):
        exit_config_error("ckpt = ???: missing; allowed: ckpt=<checkpoint file or MLflow run id>")
    try:
        check_environment()
        check_tracking_uri(cfg)
    except ConfigError as err:
        exit_config_error(str(err))
    try:
        with stop_signals(what, after), data_errors_exit():
            task(cfg)
    except EvaluateConfigError as err:
        exit_config_error(str(err))
    except Exception as err:  # unmapped failures: one paragraph, status 1
        _exit_failed(err)


def main() -> None:
    """Entry point: quote ``ckpt=<path>`` (:func:`quote_ckpt_arg`), then Hydra runs as usual."""
    sys.argv = [sys.argv[0], *quote_ckpt_arg(sys.argv[1:])]
    _main()


if __name__ == "__main__":
    main()
