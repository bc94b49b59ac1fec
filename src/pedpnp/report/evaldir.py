"""Reading the evaluation tree ``eval/<variant>/seed<k>/{metrics.json, curves.npz, figures/}``
and writing outputs atomically (a temporary file in the same folder, then ``os.replace``)."""

from __future__ import annotations

import json
import math
import os
import re
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

#: ``pedpnp.evaluate.SCHEMA`` (not imported: that module loads Lightning and MLflow, seconds that
#: the report stages do not need; tests/report pins the two equal).
SCHEMA = "pedpnp.metrics/1"
SEED_DIR = re.compile(r"^seed(\d+)$")


class ReportError(RuntimeError):
    """A missing or malformed input file; the message names it."""


def progress(msg: str) -> None:
    """One progress line on stderr (the DVC log)."""
    print(msg, file=sys.stderr, flush=True)


def discover(eval_dir: Path) -> dict[str, dict[int, Path]]:
    """``{variant: {seed: seed folder}}`` for every ``<eval_dir>/<variant>/seed<k>/``.

    A seed folder without ``metrics.json`` is an error (an evaluation that did not finish), not
    a silently smaller sample."""
    if not eval_dir.is_dir():
        raise ReportError(f"evaluation folder {eval_dir} does not exist")
    found: dict[str, dict[int, Path]] = {}
    for variant in sorted(p for p in eval_dir.iterdir() if p.is_dir()):
        seeds = {}
        for sub in sorted(variant.iterdir()):
            m = SEED_DIR.match(sub.name)
            if m and sub.is_dir():
                if not (sub / "metrics.json").is_file():
                    raise ReportError(f"{sub / 'metrics.json'} is missing")
                seeds[int(m.group(1))] = sub
        if seeds:
            found[variant.name] = dict(sorted(seeds.items()))
    return found


def load_metrics(path: Path) -> dict[str, Any]:
    """``metrics.json`` (schema ``pedpnp.metrics/1``) with ``null`` read as NaN."""
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ReportError(f"{path}: cannot read metrics: {err}") from err
    if not isinstance(data, dict) or data.get("schema") != SCHEMA:
        got = data.get("schema") if isinstance(data, dict) else type(data).__name__
        raise ReportError(f"{path}: schema is {got!r}, expected {SCHEMA!r}")
    return {k: math.nan if v is None else v for k, v in data.items()}


def metric(metrics: dict[str, Any], key: str, path: Path) -> float:
    """``metrics[key]`` as a float; a missing key is an error naming the file."""
    if key not in metrics:
        raise ReportError(f"{path}: no key {key!r}")
    return float(metrics[key])


def load_curves(path: Path) -> dict[str, np.ndarray]:
    """``curves.npz`` as ``{"scene.precision": (T, nb), ...}`` (see ``evaluate.write_curves``)."""
    try:
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError) as err:
        raise ReportError(f"{path}: cannot read curves: {err}") from err


def atomic_write(path: Path, write: Callable[[Path], None]) -> None:
    """Call ``write(tmp)`` on a temporary path beside ``path`` (same suffix, so writers that infer
    the format from it work), then move it onto ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically."""
    atomic_write(path, lambda tmp: tmp.write_text(text, encoding="utf-8"))
