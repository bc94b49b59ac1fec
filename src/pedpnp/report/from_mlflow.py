"""``python -m pedpnp.report.from_mlflow``: an MLflow experiment's test metrics as an ``eval/`` tree.

Sweeps (``python -m pedpnp.train -m ...``) log every job's test metrics to MLflow as ``test/<key>``
with the tags ``variant`` and ``seed``. This writes them as ``<out>/<variant>/seed<k>/metrics.json``
(schema ``pedpnp.metrics/1``, the file :mod:`pedpnp.evaluate` writes), so
:mod:`pedpnp.report.tables` turns a sweep into the paper's tables without re-evaluating::

    python -m pedpnp.train -m +sweep=baselines trainer.max_epochs=3 experiment_name=baselines
    python -m pedpnp.report.from_mlflow --experiment baselines --out eval-baselines
    python -m pedpnp.report.tables --eval eval-baselines --out tables-baselines

Only FINISHED runs count (a parent sweep run has no test metrics and is skipped); two runs with
the same variant and seed are an error unless ``--latest`` keeps the newer one.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

from pedpnp.core.io import atomic_write_text
from pedpnp.core.results import SCHEMA
from pedpnp.report.evaldir import ReportError, progress

PREFIX = "test/"


def collect(runs: list[Any], latest: bool = False) -> dict[tuple[str, int], dict[str, Any]]:
    """``{(variant, seed): metrics.json content}`` from MLflow ``Run`` objects (newest first when
    ``latest``). Metrics without the ``test/`` prefix are ignored; NaN becomes ``None``."""
    out: dict[tuple[str, int], dict[str, Any]] = {}
    for run in sorted(runs, key=lambda r: r.info.start_time or 0, reverse=True):
        tags, metrics = run.data.tags, run.data.metrics
        scalars = {k[len(PREFIX) :]: v for k, v in metrics.items() if k.startswith(PREFIX)}
        if run.info.status != "FINISHED" or not scalars:
            continue
        if "variant" not in tags or "seed" not in tags:
            raise ReportError(f"run {run.info.run_id} has no 'variant'/'seed' tags")
        key = (tags["variant"], int(tags["seed"]))
        if key in out:
            if latest:
                continue
            raise ReportError(
                f"two finished runs for variant {key[0]} seed {key[1]} "
                f"({out[key]['run_id']}, {run.info.run_id}); pass --latest to keep the newer"
            )
        values = {k: (None if not math.isfinite(v) else v) for k, v in sorted(scalars.items())}
        out[key] = {"schema": SCHEMA, "split": "test", "run_id": run.info.run_id, **values}
    return out


def export(tracking_uri: str, experiment: str, out: Path, latest: bool = False) -> list[Path]:
    """Write the tree; returns the ``metrics.json`` paths written."""
    import mlflow

    client = mlflow.MlflowClient(tracking_uri=tracking_uri)
    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        names = [e.name for e in client.search_experiments()]
        raise ReportError(f"no experiment {experiment!r} in {tracking_uri}; found: {names}")
    runs = client.search_runs([exp.experiment_id], max_results=50_000)
    found = collect(runs, latest=latest)
    if not found:
        raise ReportError(f"experiment {experiment!r} has no finished run with test metrics")
    paths = []
    for (variant, seed), content in sorted(found.items()):
        path = out / variant / f"seed{seed}" / "metrics.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(path, json.dumps(content, indent=1) + "\n")
        paths.append(path)
    progress(f"from_mlflow: {len(paths)} runs of {experiment!r} -> {out}")
    return paths


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m pedpnp.report.from_mlflow", description=__doc__
    )
    parser.add_argument("--tracking-uri", default="sqlite:///mlflow.db")
    parser.add_argument("--experiment", required=True)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--latest", action="store_true", help="keep the newest of duplicate runs")
    args = parser.parse_args(argv)
    try:
        export(args.tracking_uri, args.experiment, args.out, latest=args.latest)
    except ReportError as err:
        parser.exit(2, f"from_mlflow: error: {err}\n")


if __name__ == "__main__":
    main()
