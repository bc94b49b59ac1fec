"""The evaluation result files: ``metrics.json`` (schema :data:`SCHEMA`, documented key by key in
docs/metrics.md) and ``curves.npz``. The one module that writes and reads them: training's test,
``pedpnp.evaluate`` and the report stages all go through it.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from pedpnp.core.io import atomic_write, atomic_write_text

SCHEMA = "pedpnp.metrics/1"


class ResultsError(ValueError):
    """A missing or malformed result file; the message names it."""


def json_value(x: Any) -> Any:
    """NaN and infinities as ``None`` (JSON ``null``), everything else unchanged."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def write_metrics(
    path: str | os.PathLike[str], meta: dict[str, Any], scalars: dict[str, float]
) -> dict[str, Any]:
    """Write ``metrics.json``: ``schema``, then ``meta`` (what was evaluated), then every scalar as
    a float (NaN as ``null``); returns what was written."""
    out = {"schema": SCHEMA, **meta, **{k: json_value(float(v)) for k, v in scalars.items()}}
    atomic_write_text(path, json.dumps(out, indent=1, sort_keys=False, allow_nan=False) + "\n")
    return out


def read_metrics(path: str | os.PathLike[str]) -> dict[str, Any]:
    """``metrics.json`` with ``null`` read back as NaN; a wrong schema is a :class:`ResultsError`."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ResultsError(f"{path}: cannot read metrics: {err}") from err
    if not isinstance(data, dict) or data.get("schema") != SCHEMA:
        got = data.get("schema") if isinstance(data, dict) else type(data).__name__
        raise ResultsError(f"{path}: schema is {got!r}, expected {SCHEMA!r}")
    return {k: math.nan if v is None else v for k, v in data.items()}


def write_curves(path: str | os.PathLike[str], curves: dict[str, dict[str, Any]]) -> None:
    """Write ``curves.npz``: ``{group: {name: array}}`` as ``<group>.<name>`` arrays
    (``scene.precision (T, nb)``, ``scene.recall``, ``scene.thresholds (nb,)``, the same for
    ``agg``, ``calibration.bin_accuracy / bin_confidence / bin_count``). Tensors are accepted."""
    arrays = {
        f"{group}.{name}": _numpy(value)
        for group, values in curves.items()
        for name, value in values.items()
    }
    atomic_write(path, lambda tmp: np.savez_compressed(tmp, **arrays))


def read_curves(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """``curves.npz`` as ``{"scene.precision": (T, nb), ...}``."""
    try:
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError) as err:
        raise ResultsError(f"{path}: cannot read curves: {err}") from err


def _numpy(value: Any) -> np.ndarray:
    if hasattr(value, "detach"):
        value = value.detach().cpu().numpy()
    return np.asarray(value)
