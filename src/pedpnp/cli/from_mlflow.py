"""``pedpnp-from-mlflow`` (``python -m pedpnp.cli.from_mlflow``): an MLflow experiment as ``eval/``.

What is written is described in :mod:`pedpnp.report.from_mlflow`.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from pedpnp.report import from_mlflow
from pedpnp.report.evaldir import ReportError
from pedpnp.report.from_mlflow import export


def main(argv: Sequence[str] | None = None) -> int:
    """The command line; returns the exit status (2 on a missing or malformed input)."""
    parser = argparse.ArgumentParser(prog="pedpnp-from-mlflow", description=from_mlflow.__doc__)
    parser.add_argument("--tracking-uri", default="sqlite:///mlflow.db")
    parser.add_argument("--experiment", required=True)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--latest", action="store_true", help="keep the newest of duplicate runs")
    args = parser.parse_args(argv)
    try:
        export(args.tracking_uri, args.experiment, args.out, latest=args.latest)
    except ReportError as err:
        parser.exit(2, f"from_mlflow: error: {err}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
