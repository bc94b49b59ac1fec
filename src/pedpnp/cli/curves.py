"""``pedpnp-curves`` (``python -m pedpnp.cli.curves``): learning curves of an MLflow experiment.

What is read and drawn is described in :mod:`pedpnp.report.curves`.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from pedpnp.report import curves
from pedpnp.report.curves import histories, write
from pedpnp.report.evaldir import ReportError, progress


def main(argv: Sequence[str] | None = None) -> int:
    """The command line; returns the exit status (2 on a missing or malformed input)."""
    parser = argparse.ArgumentParser(prog="pedpnp-curves", description=curves.__doc__)
    parser.add_argument("--tracking-uri", default="sqlite:///mlflow.db")
    parser.add_argument("--experiment", required=True)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--title", default="")
    args = parser.parse_args(argv)
    try:
        paths = write(histories(args.tracking_uri, args.experiment), args.out, args.title)
    except ReportError as err:
        parser.exit(2, f"curves: error: {err}\n")
    progress(f"curves: wrote {', '.join(str(p) for p in paths)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
