"""The leave-one-file-out motion table of recorded data (UCY): each model next to the
constant-velocity reference scored on the same true-positive pairs, with the pairs and the
off-grid pairs behind every number.

Reads ``<eval>/<experiment>/<held-out file>/metrics.json`` (one :mod:`pedpnp.evaluate` output
per model and held-out file, e.g. ``python -m pedpnp.evaluate ckpt=<run>/model.ckpt data=ucy
+holdout=crowds_zara01 out_dir=eval-holdout/sagnn/crowds_zara01``) and writes
``<out>/holdout.md`` (per fold, then the mean over folds with model − reference tested by a
two-sided paired t-test over folds), ``<out>/holdout.csv`` (one line per fold and row) and
``<out>/metrics.json`` (flat: ``<experiment>/<key>_mean`` over folds, ``_delta`` and ``_p``
against the reference; ``<experiment>_reference_cv/<key>_mean``).

Every model row has its own reference rows, scored on that model's true positives (which differ
between models: different detections pass the operating point): the constant-velocity oracle
(``reference_cv_*``) and the stationary forecast (``motion_{ade,fde}_stationary``: the actor held
at its detected position; it has no pmf, so only its displacement columns are filled).
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pedpnp.core.io import atomic_write_text
from pedpnp.report.evaldir import ReportError, check_tree, load_metrics, metric, progress
from pedpnp.report.stats import ALPHA, compare, summarize


@dataclass(frozen=True)
class HoldoutColumn:
    """``motion_<key>`` of the model and ``reference_cv_<key>`` of its reference row."""

    key: str
    header: str
    digits: int = 2


#: The table's motion columns (distances in metres, NLL in nats).
COLUMNS: tuple[HoldoutColumn, ...] = (
    HoldoutColumn("nll", "NLL"),
    HoldoutColumn("nll_final", "NLL final"),
    HoldoutColumn("ade_argmax", "ADE argmax"),
    HoldoutColumn("fde_argmax", "FDE argmax"),
    HoldoutColumn("ade_mean", "ADE mean"),
    HoldoutColumn("fde_mean", "FDE mean"),
    HoldoutColumn("min_rmse_25_final", "minFDE@25"),
)
#: The pair counts shown beside each row (``motion_<key>`` / ``reference_cv_<key>``).
COUNTS = (("count", "TPs"), ("pairs", "pairs"), ("pairs_outside", "off-grid pairs"))
#: Row order of the models; others follow alphabetically.
ORDER = ("fcn", "sagnn", "multipath")
LABELS = {"fcn": "FCN", "sagnn": "SA-GNN", "multipath": "MultiPath"}
REFERENCE = "reference_cv"
#: The rows of each model: (source, label pattern); ``model`` reads ``motion_*``.
SOURCES = (("model", "{}"), ("cv", "CV on {}'s pairs"), ("stationary", "stationary on {}'s pairs"))


def discover_holdout(eval_dir: Path) -> dict[str, dict[str, Path]]:
    """``{experiment: {held-out file: folder}}`` for every ``<eval_dir>/<exp>/<file>/metrics.json``;
    a fold folder without ``metrics.json`` is an error, not a smaller table."""
    if not eval_dir.is_dir():
        raise ReportError(f"evaluation folder {eval_dir} does not exist")
    found: dict[str, dict[str, Path]] = {}
    for exp in sorted(p for p in eval_dir.iterdir() if p.is_dir()):
        folds = {}
        for fold in sorted(p for p in exp.iterdir() if p.is_dir()):
            if not (fold / "metrics.json").is_file():
                raise ReportError(f"{fold / 'metrics.json'} is missing")
            folds[fold.name] = fold
        if folds:
            found[exp.name] = folds
    if not found:
        raise ReportError(f"no <experiment>/<held-out file>/metrics.json under {eval_dir}")
    return found


def _ordered(experiments: list[str]) -> list[str]:
    known = [e for e in ORDER if e in experiments]
    return known + sorted(e for e in experiments if e not in ORDER)


def _values(m: dict[str, Any], source: str, path: Path) -> dict[str, float]:
    """The columns and counts of one source (see :data:`SOURCES`) from one ``metrics.json``."""
    counts = {k: metric(m, f"motion_{k}", path) for k, _ in COUNTS}
    if source == "stationary":  # one trajectory: argmax = mean = the detected position
        ade, fde = (metric(m, f"motion_{k}_stationary", path) for k in ("ade", "fde"))
        fixed = {"ade_argmax": ade, "fde_argmax": fde, "ade_mean": ade, "fde_mean": fde}
        return {c.key: fixed.get(c.key, math.nan) for c in COLUMNS} | counts
    prefix = "motion" if source == "model" else REFERENCE
    keys = [c.key for c in COLUMNS] + [k for k, _ in COUNTS]
    return {k: metric(m, f"{prefix}_{k}", path) for k in keys}


@dataclass
class Holdout:
    """Per source (:data:`SOURCES`), experiment and fold: the ``COLUMNS`` and ``COUNTS`` values."""

    folds: list[str]
    experiments: list[str]
    values: dict[str, dict[str, dict[str, dict[str, float]]]]

    def series(self, source: str, exp: str, key: str) -> dict[int, float]:
        """``{fold index: value}`` of ``key`` for ``exp`` from ``source``."""
        per = self.values[source][exp]
        return {i: per[f][key] for i, f in enumerate(self.folds) if f in per}


def build_holdout(eval_dir: Path) -> Holdout:
    """Read every fold of every experiment under ``eval_dir``."""
    found = discover_holdout(eval_dir)
    metrics = {d: load_metrics(d / "metrics.json") for per in found.values() for d in per.values()}
    check_tree(metrics, found)  # one horizon, step, split and scale; each file under its model
    folds = sorted({f for per in found.values() for f in per})
    values: dict[str, dict[str, dict[str, dict[str, float]]]] = {s: {} for s, _ in SOURCES}
    for exp, per in found.items():
        for source, _ in SOURCES:
            values[source][exp] = {}
        for fold, folder in per.items():
            path = folder / "metrics.json"
            m = metrics[folder]
            for source, _ in SOURCES:
                values[source][exp][fold] = _values(m, source, path)
    return Holdout(folds, _ordered(list(found)), values)


def _fmt(x: float, digits: int = 2) -> str:
    return f"{x:.{digits}f}" if math.isfinite(x) else "—"


def _count(v: dict[str, float]) -> list[str]:
    off = v["pairs_outside"]
    share = 100 * off / v["pairs"] if v["pairs"] else math.nan
    return [f"{v['count']:.0f}", f"{v['pairs']:.0f}", f"{off:.0f} ({_fmt(share, 1)} %)"]


def _md(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in rows])


def _label(exp: str) -> str:
    return LABELS.get(exp, exp)


def _mean_sd(values: dict[int, float], digits: int = 2) -> str:
    """Mean ± sample std over the finite folds (:func:`~pedpnp.report.stats.summarize`); "—"
    where no fold has a value (a reference without that column)."""
    summary = summarize(values)
    return summary.format(digits=digits) if summary.n else "—"


def _fold_rows(h: Holdout) -> Iterator[tuple[str, str, str, str, dict[str, float]]]:
    """``(fold, experiment, source, label pattern, values)`` in table order: per fold, per
    experiment evaluated on it, the model and then its references."""
    for fold in h.folds:
        for exp in h.experiments:
            if fold in h.values["model"][exp]:
                for source, pattern in SOURCES:
                    yield fold, exp, source, pattern, h.values[source][exp][fold]


def render_markdown(h: Holdout) -> str:
    """Per-fold table, summary over folds with paired tests, footnotes."""
    head = ["held-out file", "row", *(c.header for c in COLUMNS), *(n for _, n in COUNTS)]
    rows = [
        [
            fold,
            pattern.format(_label(exp)),
            *(_fmt(v[c.key], c.digits) for c in COLUMNS),
            *_count(v),
        ]
        for fold, exp, _, pattern, v in _fold_rows(h)
    ]
    summary_head = ["row", "folds", *(c.header for c in COLUMNS)]
    summary, tests = [], []
    for exp in h.experiments:
        n = len(h.values["model"][exp])
        for source, pattern in SOURCES:
            cells = [_mean_sd(h.series(source, exp, c.key), c.digits) for c in COLUMNS]
            summary.append([pattern.format(_label(exp)), str(n), *cells])
        for source, name in (("cv", "CV"), ("stationary", "stationary")):
            cells = []
            for c in COLUMNS:
                ref = h.series(source, exp, c.key)
                has = any(math.isfinite(v) for v in ref.values())
                cells.append(compare(h.series("model", exp, c.key), ref).format() if has else "—")
            tests.append([f"{_label(exp)} − {name}", *cells])
    parts = [
        "## Leave-one-file-out motion forecasting on recorded tracks",
        "",
        "Per held-out file (test split); every model row is followed by two references scored on "
        "that model's own true-positive pairs:",
        "",
        _md(head, rows),
        "",
        "Mean ± sample std over the held-out files:",
        "",
        _md(summary_head, summary),
        "",
        "Model − reference, two-sided paired t-test over the held-out files:",
        "",
        _md(["row", *(c.header for c in COLUMNS)], tests),
        "",
        "1. NLL in nats (`motion_nll`: mean over every valid (actor, step) pair; `_final`: last "
        "step), distances in metres: ADE / FDE of the argmax and of the expected (pmf-mean) "
        "trajectory (ADE per true positive over its valid steps, then the mean), minFDE@25 the "
        "nearest of the 25 most probable cells at the last step. Off-grid truths are scored, "
        "never dropped (border-cell NLL, distances to the true position): their pairs are "
        "counted in the last column.",
        "2. CV (constant velocity): an oracle the models lack, the labelled t0 velocity "
        "extrapolated as an isotropic Gaussian (per-step sigma fitted on the fold's training "
        "files), discretised on the same actor grid and scored on the same pairs. Stationary: "
        "the actor held at its detected position (no pmf: displacement columns only, — "
        "elsewhere).",
        f"3. (n.s.) = not significant at α={ALPHA:g}, uncorrected; one fold per held-out file "
        "(the folds, not seeds, are the replicates).",
        "",
    ]
    return "\n".join(parts)


def render_csv(h: Holdout) -> str:
    """One line per fold, experiment and source (model or a reference)."""
    keys = [c.key for c in COLUMNS] + [k for k, _ in COUNTS]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["fold", "experiment", "row", *keys])
    for fold, exp, source, _, v in _fold_rows(h):
        w.writerow([fold, exp, source, *(repr(v[k]) if math.isfinite(v[k]) else "" for k in keys)])
    return buf.getvalue()


def flat_metrics(h: Holdout) -> dict[str, float]:
    """``<exp>/<key>_mean`` over folds, ``<exp>_<source>/<key>_mean`` of each reference and
    ``<exp>/<key>_delta_<source>`` / ``_p_<source>`` (model − reference, paired over folds);
    finite values only."""
    out: dict[str, float] = {}
    for exp in h.experiments:
        out[f"{exp}/n_folds"] = float(len(h.values["model"][exp]))
        for c in COLUMNS:
            mod = h.series("model", exp, c.key)
            items = [(f"{exp}/{c.key}_mean", summarize(mod).mean)]
            for source, _ in SOURCES[1:]:
                ref = h.series(source, exp, c.key)
                t = compare(mod, ref)
                items += [
                    (f"{exp}_{source}/{c.key}_mean", summarize(ref).mean),
                    (f"{exp}/{c.key}_delta_{source}", t.delta),
                    (f"{exp}/{c.key}_p_{source}", t.p),
                ]
            out |= {k: v for k, v in items if math.isfinite(v)}
    return out


def make_holdout(eval_dir: Path, out_dir: Path) -> Holdout:
    """Build and write ``holdout.md``, ``holdout.csv`` and ``metrics.json`` into ``out_dir``."""
    h = build_holdout(eval_dir)
    progress(f"holdout: {len(h.experiments)} experiments, {len(h.folds)} held-out files")
    atomic_write_text(out_dir / "holdout.md", render_markdown(h))
    atomic_write_text(out_dir / "holdout.csv", render_csv(h))
    flat = flat_metrics(h)
    atomic_write_text(out_dir / "metrics.json", json.dumps(flat, indent=1, sort_keys=True) + "\n")
    progress(f"holdout: -> {out_dir}/holdout.{{md,csv}}, metrics.json ({len(flat)} values)")
    return h
