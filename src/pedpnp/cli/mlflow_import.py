"""``pedpnp-mlflow-import <folder> [--tracking-uri URI]``: log a run's offline MLflow log.

A run whose MLflow store was unreachable wrote ``<folder>/mlflow_offline.jsonl``
(:class:`pedpnp.runs.logger.ResilientMLFlowLogger`); this puts it into MLflow, into the same run
when that run exists. Also ``python -m pedpnp.cli.mlflow_import <folder>``.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence

from pedpnp.runs.logger import OFFLINE_LOG, import_offline


def main(argv: Sequence[str] | None = None) -> int:
    """The command line; returns the exit status."""
    parser = argparse.ArgumentParser(prog="pedpnp-mlflow-import", description=__doc__)
    parser.add_argument("folder", help=f"the run's output folder (holding {OFFLINE_LOG})")
    parser.add_argument("--tracking-uri", default=None, help="default: the URI the run used")
    args = parser.parse_args(argv)
    try:
        run_id = import_offline(args.folder, args.tracking_uri)
    except (OSError, ValueError) as err:
        parser.exit(2, f"pedpnp-mlflow-import: error: {err}\n")
    print(f"imported {args.folder} into MLflow run {run_id}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
