"""Reading the evaluation tree ``eval/<variant>/seed<k>/{metrics.json, curves.npz, figures/}``
and writing outputs atomically (a temporary file in the same folder, then ``os.replace``)."""

from __future__ import annotations

import re
import sys
from pathlib import Path
from typing import Any

import numpy as np

from pedpnp.core.results import ResultsError, read_bootstrap, read_curves, read_metrics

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
        seeds: dict[int, Path] = {}
        for sub in sorted(variant.iterdir()):
            m = SEED_DIR.match(sub.name)
            if m and sub.is_dir():
                if not (sub / "metrics.json").is_file():
                    raise ReportError(f"{sub / 'metrics.json'} is missing")
                seed = int(m.group(1))
                if seed in seeds:
                    raise ReportError(
                        f"{seeds[seed]} and {sub} are both seed {seed}; keep one (seed{seed})"
                    )
                seeds[seed] = sub
        if seeds:
            found[variant.name] = dict(sorted(seeds.items()))
    if not found:
        raise ReportError(f"{eval_dir}: no evaluation in it (no <variant>/seed<k>/metrics.json)")
    return found


#: meta fields every ``metrics.json`` of one report must share (None / absent: not recorded)
SHARED_META = ("split", "num_steps", "dt", "data", "scale")


def existing_store(tracking_uri: str) -> str:
    """``tracking_uri`` when it names a store that exists; a ``sqlite:///<file>`` whose file is
    missing is a :class:`ReportError` (opening it would create an empty database there, and the
    report would say only that the experiment is not in it). Servers are not checked here."""
    if tracking_uri.startswith("sqlite:///"):
        path = Path(tracking_uri.removeprefix("sqlite:///"))
        if not path.is_file():
            raise ReportError(
                f"no MLflow store at {path} ({tracking_uri}); check --tracking-uri "
                "(pedpnp.train writes sqlite:///<PEDPNP_MLFLOW_DIR or the checkout>/mlflow.db)"
            )
    return tracking_uri


def check_tree(metrics: dict[Path, dict[str, Any]], found: dict[str, dict[int, Path]]) -> None:
    """Refuse a tree that mixes settings or files an evaluation under the wrong variant: every
    :data:`SHARED_META` field one file records must be the same in all that record it, and a
    recorded ``experiment`` must be its variant folder's name. Raises :class:`ReportError`
    naming the files."""
    for key in SHARED_META:
        seen: dict[Any, Path] = {}
        for d, m in metrics.items():
            if m.get(key) is not None:
                seen.setdefault(m[key], d / "metrics.json")
        if len(seen) > 1:
            listed = "; ".join(f"{v!r} in {p}" for v, p in seen.items())
            raise ReportError(f"the evaluations disagree on {key}: {listed}; report one setting")
    for variant, seeds in found.items():
        for d in seeds.values():
            exp = metrics[d].get("experiment")
            if exp is not None and exp != variant:
                raise ReportError(
                    f"{d / 'metrics.json'}: evaluated as experiment {exp!r}, filed under {variant}"
                )


def load_metrics(path: Path) -> dict[str, Any]:
    """``metrics.json`` (:func:`pedpnp.core.results.read_metrics`), errors as :class:`ReportError`."""
    try:
        return read_metrics(path)
    except ResultsError as err:
        raise ReportError(str(err)) from err


def metric(metrics: dict[str, Any], key: str, path: Path) -> float:
    """``metrics[key]`` as a float; a missing key is an error naming the file."""
    if key not in metrics:
        raise ReportError(f"{path}: no key {key!r}")
    return float(metrics[key])


def load_bootstraps(folders: list[Path]) -> dict[Path, dict[str, np.ndarray]]:
    """``{folder: {key: (B,) replicates}}`` of the folders that hold a ``bootstrap.npz``
    (:func:`pedpnp.core.results.read_bootstrap`). Their draws must be the same: one scene list,
    one draw seed and one number of draws in all, else a :class:`ReportError` names two files
    that differ (their intervals would not average draw by draw)."""
    out: dict[Path, dict[str, np.ndarray]] = {}
    first: tuple[Path, tuple] | None = None
    for d in folders:
        path = d / "bootstrap.npz"
        if not path.is_file():
            continue
        try:
            boot = read_bootstrap(path)
        except ResultsError as err:
            raise ReportError(str(err)) from err
        draws = next(iter(boot["values"].values()), np.empty(0)).shape[0]
        sig = (tuple(boot["scenes"]), boot["seed"], draws)
        if first is None:
            first = (path, sig)
        elif sig != first[1]:
            what = ["test scenes", "draw seed", "number of draws"]
            bad = next(w for w, a, b in zip(what, sig, first[1], strict=True) if a != b)
            raise ReportError(
                f"{path} and {first[0]} differ in their {bad}; rerun evaluate with one "
                "bootstrap.seed and bootstrap.replicates on one test split"
            )
        out[d] = boot["values"]
    return out


def load_curves(path: Path) -> dict[str, np.ndarray]:
    """``curves.npz`` (:func:`pedpnp.core.results.read_curves`), errors as :class:`ReportError`."""
    try:
        return read_curves(path)
    except ResultsError as err:
        raise ReportError(str(err)) from err
