"""``pedpnp-holdout`` (``python -m pedpnp.cli.holdout``): the leave-one-file-out motion table.

What is read and written is described in :mod:`pedpnp.report.holdout`.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from pedpnp.report.evaldir import ReportError
from pedpnp.report.holdout import make_holdout


def main(argv: Sequence[str] | None = None) -> int:
    """The command line; returns the exit status (2 on a missing or malformed input)."""
    parser = argparse.ArgumentParser(
        prog="pedpnp-holdout",
        description="Leave-one-file-out motion table (Markdown, CSV, metrics.json) from "
        "<eval>/<experiment>/<held-out file>/metrics.json.",
    )
    parser.add_argument("--eval", type=Path, required=True, help="evaluation tree")
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    args = parser.parse_args(argv)
    try:
        make_holdout(args.eval, args.out)
    except ReportError as err:
        print(f"holdout: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
