"""``pedpnp-mlflow-import <folder> [--tracking-uri URI]``: log a run's offline MLflow log.

A run whose MLflow store was unreachable wrote ``<folder>/mlflow_offline.jsonl``
(:class:`pedpnp.runs.logger.ResilientMLFlowLogger`); this puts it into MLflow, into the same run
when that run exists (or an earlier import created it): metrics, params, tags, the checkpoints,
``config.yaml`` and the figures. Running it again adds nothing; a truncated last line (the run was
killed while writing it) is skipped with a warning. Also ``python -m pedpnp.cli.mlflow_import``.

Exit status: 0 imported, 1 the MLflow store cannot be used (locked, corrupt, unreachable), 2 no
such folder or log, or not an offline log.
"""

from __future__ import annotations

import argparse
import logging
from collections.abc import Sequence

from pedpnp.runs.logger import OFFLINE_LOG, import_offline_log, store_errors


def main(argv: Sequence[str] | None = None) -> int:
    """The command line; returns the exit status."""
    parser = argparse.ArgumentParser(prog="pedpnp-mlflow-import", description=__doc__)
    parser.add_argument("folder", help=f"the run's output folder (holding {OFFLINE_LOG})")
    parser.add_argument("--tracking-uri", default=None, help="default: the URI the run used")
    args = parser.parse_args(argv)
    logging.basicConfig(format="pedpnp-mlflow-import: %(levelname)s: %(message)s")
    try:
        done = import_offline_log(args.folder, args.tracking_uri)
    except (OSError, ValueError) as err:
        parser.exit(2, f"pedpnp-mlflow-import: error: {err}\n")
    except store_errors() as err:
        text = " ".join(str(err).split())[:500]
        parser.exit(1, f"pedpnp-mlflow-import: error: MLflow: {type(err).__name__}: {text}\n")
    how = "new MLflow run" if done.created else "MLflow run"
    print(
        f"imported {args.folder} into {how} {done.run_id}: {done.metrics} metric values "
        f"({done.metrics_present} already there), {done.params} params, {done.artifacts} "
        f"artifacts, status {done.status or 'RUNNING (still going)'}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
