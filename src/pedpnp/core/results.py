"""The evaluation result files: ``metrics.json`` (schema :data:`SCHEMA`, documented key by key in
docs/metrics.md) and ``curves.npz``. The one module that writes and reads them: training's test,
``pedpnp.evaluate`` and the report stages all go through it.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import zipfile
import zlib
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


#: What ``np.load`` of a truncated, bit-flipped or foreign ``.npz`` raises: the zip reader's
#: errors (a bad CRC, a cut central directory), zlib's, a short read, a missing or pickled member.
_UNREADABLE = (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, zlib.error)


def read_curves(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """``curves.npz`` as ``{"scene.precision": (T, nb), ...}``."""
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except _UNREADABLE as err:
        raise ResultsError(f"{path}: cannot read curves: {type(err).__name__}: {err}") from err


def _pct(v: Any) -> str:
    return f"{100 * float(v):.2f} %" if _finite(v) else "n/a"


def _num(v: Any, unit: str = "") -> str:
    return f"{float(v):.2f}{unit}" if _finite(v) else "n/a"


def _finite(v: Any) -> bool:
    return isinstance(v, (int, float)) and math.isfinite(float(v))


def headline(scalars: dict[str, Any]) -> list[str]:
    """The few numbers a person reads first, from test scalars: the operating point, scene
    occupancy (and its P_agg), motion at the final step against the stationary forecast and the
    constant-velocity reference, detection AP; ``n/a`` where undefined or absent."""
    g = scalars.get
    ade_fde = "{}/{} m".format
    return [
        f"operating point: detections cut at {_num(g('op_threshold'))} "
        f"(test recall {_pct(g('op_recall'))}, precision {_pct(g('op_precision'))})",
        f"scene occupancy: Avg. mAP {_pct(g('scene_avg_map'))}, Final mAP "
        f"{_pct(g('scene_final_map'))}, ACE {_num(g('scene_ace'), ' %')}; its P_agg Avg. mAP "
        f"{_pct(g('agg_avg_map'))}",
        f"motion: NLL (final step) {_num(g('motion_nll_final'))}, ADE/FDE "
        + ade_fde(_num(g("motion_ade_argmax")), _num(g("motion_fde_argmax")))
        + "; stationary "
        + ade_fde(_num(g("motion_ade_stationary")), _num(g("motion_fde_stationary")))
        + ", constant velocity (oracle) "
        + ade_fde(_num(g("reference_cv_ade_argmax")), _num(g("reference_cv_fde_argmax"))),
        f"detection: AP@0.5 m {_pct(g('det_ap_0.5'))}",
    ]


#: The folder inside a result folder where a writer stages its files (:func:`staging`).
STAGING = ".partial"


def staging(out_dir: str | os.PathLike[str]) -> Path:
    """An empty ``out_dir/.partial/`` to write a result set into; what an interrupted writer left
    there before is removed. :func:`publish` moves the set into ``out_dir``."""
    stage = Path(out_dir) / STAGING
    shutil.rmtree(stage, ignore_errors=True)
    stage.mkdir(parents=True)
    return stage


def publish(stage: str | os.PathLike[str], last: str = "metrics.json") -> list[Path]:
    """Move every entry of ``stage`` (:func:`staging`) into its parent, replacing what is there,
    ``last`` after all others, and remove ``stage``; returns the published paths. The old ``last``
    goes first, so a reader that finds ``last`` finds a complete set from one run: a writer killed
    before this call leaves the parent as it was, one killed during it leaves no ``last``."""
    stage = Path(stage)
    out_dir = stage.parent
    (out_dir / last).unlink(missing_ok=True)
    entries = sorted(stage.iterdir(), key=lambda p: (p.name == last, p.name))
    published = []
    for entry in entries:
        target = out_dir / entry.name
        if target.is_dir() and not target.is_symlink():
            shutil.rmtree(target)
        os.replace(entry, target)
        published.append(target)
    stage.rmdir()
    return published


BOOTSTRAP_SCHEMA = "pedpnp.bootstrap/1"


def write_bootstrap(
    path: str | os.PathLike[str],
    keys: list[str],
    values: np.ndarray,
    scenes: list[str],
    seed: int,
) -> None:
    """Write ``bootstrap.npz``: ``values (B, K)`` (float32) the ``keys (K,)`` of ``metrics.json``
    on ``B`` resamples of the test ``scenes (S,)`` drawn with ``seed``
    (:mod:`pedpnp.metrics.bootstrap`)."""
    values = np.asarray(values, dtype=np.float32)
    if values.ndim != 2 or values.shape[1] != len(keys):
        raise ValueError(f"bootstrap values {values.shape} for {len(keys)} keys")
    arrays = {
        "schema": np.array(BOOTSTRAP_SCHEMA),
        "keys": np.array(keys, dtype=str),
        "values": values,
        "scenes": np.array(scenes, dtype=str),
        "seed": np.array(int(seed)),
    }
    atomic_write(path, lambda tmp: np.savez_compressed(tmp, **arrays))


def read_bootstrap(path: str | os.PathLike[str]) -> dict[str, Any]:
    """``bootstrap.npz`` as ``{"values": {key: (B,) float64}, "scenes": [...], "seed": int}``;
    a file that is not one is a :class:`ResultsError` naming it."""
    try:
        with np.load(path, allow_pickle=False) as z:
            if str(z["schema"]) != BOOTSTRAP_SCHEMA:
                raise ResultsError(
                    f"{path}: schema {str(z['schema'])!r}, expected {BOOTSTRAP_SCHEMA!r}"
                )
            keys, values = [str(k) for k in z["keys"]], z["values"].astype(np.float64)
            if values.ndim != 2 or values.shape[1] != len(keys):
                raise ResultsError(f"{path}: values {values.shape} for {len(keys)} keys")
            return {
                "values": {k: values[:, i] for i, k in enumerate(keys)},
                "scenes": [str(s) for s in z["scenes"]],
                "seed": int(z["seed"]),
            }
    except ResultsError:
        raise
    except _UNREADABLE as err:
        raise ResultsError(
            f"{path}: cannot read the bootstrap: {type(err).__name__}: {err}"
        ) from err


def _numpy(value: Any) -> np.ndarray:
    if hasattr(value, "detach"):
        value = value.detach().cpu().numpy()
    return np.asarray(value)
