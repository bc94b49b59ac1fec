"""``pedpnp-figures`` (``python -m pedpnp.cli.figures``): PR curves, reliability diagrams, BEV grids.

The DVC ``figures`` stage; what is written is described in :mod:`pedpnp.report.figures`.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from pedpnp.report.evaldir import ReportError
from pedpnp.report.figures import make_figures


def main(argv: Sequence[str] | None = None) -> int:
    """The command line; returns the exit status (2 on a missing or malformed input)."""
    parser = argparse.ArgumentParser(
        prog="pedpnp-figures",
        description="PR curves, reliability diagrams and BEV panel grids of the main and "
        "ablation variants from eval/<variant>/seed<k>/.",
    )
    parser.add_argument("--eval", type=Path, default=Path("eval"), help="evaluation tree (eval)")
    parser.add_argument("--out", type=Path, default=Path("figures"), help="output (figures)")
    parser.add_argument("--step", type=int, default=None, help="PR step, 1-based (final)")
    parser.add_argument("--scenarios", type=int, default=2, help="BEV panels per variant (2)")
    args = parser.parse_args(argv)
    if args.scenarios < 1 or (args.step is not None and args.step < 1):
        parser.error("--scenarios and --step must be at least 1")
    try:
        make_figures(args.eval, args.out, args.step, args.scenarios)
    except ReportError as err:
        print(f"figures: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
