"""``pedpnp-tables`` (``python -m pedpnp.cli.tables``): the paper's tables from an ``eval/`` tree.

The DVC ``tables`` stage; what is written is described in :mod:`pedpnp.report.tables`.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from pedpnp.report.evaldir import ReportError
from pedpnp.report.spec import TABLE_SETS
from pedpnp.report.tables import DEFAULT_PAPER, DETECTION_PAPER_NAME, make_tables


def main(argv: Sequence[str] | None = None) -> int:
    """The command line; returns the exit status (2 on a missing or malformed input)."""
    parser = argparse.ArgumentParser(
        prog="pedpnp-tables",
        description="The paper's tables (Markdown, LaTeX, CSV) and metrics.json from "
        "eval/<variant>/seed<k>/metrics.json.",
    )
    parser.add_argument("--eval", type=Path, default=Path("eval"), help="evaluation tree (eval)")
    parser.add_argument("--out", type=Path, default=Path("tables"), help="output folder (tables)")
    parser.add_argument(
        "--paper",
        type=Path,
        default=DEFAULT_PAPER,
        help=f"paper tables CSV (default: the packaged copy, {DEFAULT_PAPER})",
    )
    parser.add_argument(
        "--paper-detection",
        type=Path,
        default=None,
        help=f"the paper's nuScenes detection CSV (<--paper folder>/{DETECTION_PAPER_NAME})",
    )
    parser.add_argument(
        "--data",
        choices=sorted(TABLE_SETS),
        default="simtown",
        help="which tables: simtown (the ATG4D tables) or nuscenes (default simtown)",
    )
    parser.add_argument(
        "--metrics", type=Path, default=None, help="flat metrics JSON (<out>/metrics.json)"
    )
    args = parser.parse_args(argv)
    try:
        make_tables(args.eval, args.out, args.paper, args.metrics, args.data, args.paper_detection)
    except ReportError as err:
        print(f"tables: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
