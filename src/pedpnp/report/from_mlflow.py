"""``python -m pedpnp.cli.from_mlflow``: an MLflow experiment's test metrics as an ``eval/`` tree.

Sweeps (``python -m pedpnp.train -m ...``) log every job's test metrics to MLflow as ``test/<key>``
with the tags ``experiment`` and ``seed``. This writes them as
``<out>/<experiment>/seed<k>/metrics.json``
(schema ``pedpnp.metrics/1``, the file :mod:`pedpnp.evaluate` writes), so
:mod:`pedpnp.report.tables` turns a sweep into the paper's tables without re-evaluating::

    python -m pedpnp.train -m +sweep=baselines trainer.max_epochs=3 experiment_name=baselines
    python -m pedpnp.cli.from_mlflow --experiment baselines --out eval-baselines
    python -m pedpnp.cli.tables --eval eval-baselines --out tables-baselines

Only FINISHED runs count (a parent sweep run has no test metrics and is skipped); two runs with
the same experiment and seed are an error unless ``--latest`` keeps the newer one.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from pedpnp.core.io import atomic_write_text
from pedpnp.core.results import SCHEMA
from pedpnp.report.evaldir import ReportError, existing_store, progress

PREFIX = "test/"


def collect(runs: list[Any], latest: bool = False) -> dict[tuple[str, int], dict[str, Any]]:
    """``{(experiment, seed): metrics.json content}`` from MLflow ``Run`` objects (newest first when
    ``latest``). Metrics without the ``test/`` prefix are ignored; NaN becomes ``None``."""
    out: dict[tuple[str, int], dict[str, Any]] = {}
    for run in sorted(runs, key=lambda r: r.info.start_time or 0, reverse=True):
        tags, metrics = run.data.tags, run.data.metrics
        scalars = {k[len(PREFIX) :]: v for k, v in metrics.items() if k.startswith(PREFIX)}
        if run.info.status != "FINISHED" or not scalars:
            continue
        name = tags.get("experiment", tags.get("variant"))  # "variant": runs before the rename
        if name is None or "seed" not in tags:
            raise ReportError(f"run {run.info.run_id} has no 'experiment'/'seed' tags")
        key = (name, int(tags["seed"]))
        if key in out:
            if latest:
                continue
            raise ReportError(
                f"two finished runs for experiment {key[0]} seed {key[1]} "
                f"({out[key]['run_id']}, {run.info.run_id}); pass --latest to keep the newer"
            )
        values = {k: (None if not math.isfinite(v) else v) for k, v in sorted(scalars.items())}
        out[key] = {"schema": SCHEMA, "split": "test", "run_id": run.info.run_id, **values}
    return out


def export(tracking_uri: str, experiment: str, out: Path, latest: bool = False) -> list[Path]:
    """Write the tree; returns the ``metrics.json`` paths written."""
    from pedpnp.core.mlflow_store import open_client

    client = open_client(existing_store(tracking_uri))
    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        names = [e.name for e in client.search_experiments()]
        raise ReportError(f"no experiment {experiment!r} in {tracking_uri}; found: {names}")
    runs = client.search_runs([exp.experiment_id], max_results=50_000)
    found = collect(runs, latest=latest)
    if not found:
        raise ReportError(f"experiment {experiment!r} has no finished run with test metrics")
    paths = []
    for (name, seed), content in sorted(found.items()):
        path = out / name / f"seed{seed}" / "metrics.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(path, json.dumps(content, indent=1) + "\n")
        paths.append(path)
    progress(f"from_mlflow: {len(paths)} runs of {experiment!r} -> {out}")
    return paths
