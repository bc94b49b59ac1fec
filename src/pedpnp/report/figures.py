"""``python -m pedpnp.cli.figures --eval eval --out figures [--step T] [--scenarios 2]``.

For the variants of the paper's main comparison and of its ablation (the rows of
:data:`pedpnp.report.spec.TABLES` ``main`` and ``ablation``), writes into ``<out>/``:

* ``pr_<group>.png``: every variant's scene-occupancy PR curve on one plot, at one future step
  (default the final one, the table's "Final mAP"; ``--step`` picks another, 1-based), with the
  step's AP from ``metrics.json`` in the legend; ``pr_<group>.csv`` (``variant,recall,precision``,
  at most :data:`CSV_POINTS` points per variant) and the same split by variant,
  ``pr_<group>/<variant>.csv`` (``recall,precision``), for ``dvc plots`` (which draws one series
  per file: it has no group-by-column template);
* ``reliability_<group>.png``: the reliability diagrams side by side (one column per variant,
  :func:`pedpnp.viz.plots.reliability_diagram`, ACE and MCE in the title);
  ``reliability_<group>.csv`` (``variant,confidence,accuracy,count``, non-empty bins);
* ``bev_<group>.png``: the qualitative panels, rows = variants, columns = scenarios
  (``figures/bev_00.png``, ``bev_01.png`` ... of each evaluation: the first test frames, the same
  for every variant).

Curves and panels come from each variant's first (lowest) seed, named in the legend or label:
PR and reliability curves of different seeds are not averaged. A variant without results is left
out, and the figure says so at its foot.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.image as mpimg
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.figure import Figure

from pedpnp.core.io import atomic_write, atomic_write_text
from pedpnp.report.evaldir import (
    ReportError,
    check_tree,
    discover,
    load_curves,
    load_metrics,
    metric,
    progress,
)
from pedpnp.report.spec import table
from pedpnp.viz.plots import reliability_diagram

GROUPS = ("main", "ablation")
CSV_POINTS = 200


@dataclass(frozen=True)
class Entry:
    """One plotted variant: the table row's label, the variant, and its first seed's folder."""

    label: str
    variant: str
    seed: int
    folder: Path

    @property
    def name(self) -> str:
        """``label (variant, seed k)``: the legend / title text."""
        return f"{self.label} ({self.variant}, seed {self.seed})"


def group_entries(group: str, found: dict[str, dict[int, Path]]) -> tuple[list[Entry], list[str]]:
    """The evaluated variants of table ``group`` in its row order, and the rows not evaluated
    (reference rows have no scene output of their own: left out)."""
    entries, missing = [], []
    for row in table(group).rows:
        if row.motion_from is not None:
            continue
        variant = next((v for v in row.experiments if v in found), None)
        if variant is None:
            missing.append(f"{row.label} ({'/'.join(row.experiments)})")
            continue
        seed, folder = next(iter(found[variant].items()))
        entries.append(Entry(row.label, variant, seed, folder))
    return entries, missing


def _note_missing(fig: Figure, missing: Sequence[str]) -> None:
    if missing:
        fig.text(0.01, 0.005, "not evaluated: " + ", ".join(missing), fontsize=7, color="grey",
                 ha="left", va="bottom", wrap=True)  # fmt: skip


def pr_figure(
    curves: Mapping[str, tuple[np.ndarray, np.ndarray]], title: str, missing: Sequence[str] = ()
) -> Figure:
    """Precision vs recall, one line per ``{legend label: (recall, precision)}`` entry."""
    fig, ax = plt.subplots(figsize=(6, 5), dpi=100)
    colours = plt.cm.tab10(np.arange(max(len(curves), 1)) % 10)
    for (label, (recall, precision)), colour in zip(curves.items(), colours, strict=False):
        ax.plot(recall, precision, color=colour, lw=1.5, label=label)
    ax.set(xlabel="recall", ylabel="precision", xlim=(0, 1), ylim=(0, 1.02), title=title)
    ax.grid(alpha=0.3)
    if curves:
        ax.legend(fontsize=7, loc="upper right")
    else:
        ax.text(0.5, 0.5, "no variant evaluated", ha="center", transform=ax.transAxes)
    fig.tight_layout(rect=(0, 0.04, 1, 1))
    _note_missing(fig, missing)
    return fig


def reliability_figure(
    calibrations: Mapping[str, tuple[Mapping[str, np.ndarray], float, float]],
    missing: Sequence[str] = (),
) -> Figure:
    """One reliability diagram per ``{title: (calibration bins, ACE, MCE)}`` entry, side by side."""
    n = max(len(calibrations), 1)
    fig, axes = plt.subplots(2, n, figsize=(3.6 * n, 5.8), dpi=100, squeeze=False,
                             gridspec_kw={"height_ratios": [3, 1]})  # fmt: skip
    for i, (title, (calib, ace, mce)) in enumerate(calibrations.items()):
        reliability_diagram(dict(calib), ace, mce, axes=(axes[0, i], axes[1, i]))
        axes[0, i].set_title(f"{title}\nACE {ace:.2f} %  MCE {mce:.2f} %", fontsize=8)
    if not calibrations:
        axes[0, 0].text(0.5, 0.5, "no variant evaluated", ha="center")
    fig.suptitle("scene occupancy reliability (steps pooled)")
    fig.tight_layout(rect=(0, 0.04, 1, 1))
    _note_missing(fig, missing)
    return fig


def bev_grid(
    panels: Mapping[str, Sequence[Path]], scenarios: int, missing: Sequence[str] = ()
) -> Figure:
    """``{row label: [bev_00.png, bev_01.png, ...]}`` as an image grid, rows = variants,
    columns = scenarios; a missing PNG leaves its cell with a note."""
    rows = max(len(panels), 1)
    fig, axes = plt.subplots(rows, scenarios, figsize=(6 * scenarios, 2.3 * rows + 0.4),
                             dpi=150, squeeze=False)  # fmt: skip
    for i, (label, paths) in enumerate(panels.items()):
        for j in range(scenarios):
            ax = axes[i, j]
            ax.set_xticks([])
            ax.set_yticks([])
            path = paths[j] if j < len(paths) else None
            if path is not None and path.is_file():
                ax.imshow(mpimg.imread(path))
            else:
                ax.text(0.5, 0.5, f"missing {path.name if path else ''}", ha="center",
                        transform=ax.transAxes)  # fmt: skip
            if j == 0:
                ax.set_ylabel(label, fontsize=7)
            if i == 0:
                ax.set_title(f"scenario {j} (bev_{j:02d}.png)", fontsize=9)
    if not panels:
        axes[0, 0].text(0.5, 0.5, "no variant evaluated", ha="center")
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    _note_missing(fig, missing)
    return fig


def thin(recall: np.ndarray, precision: np.ndarray, points: int = CSV_POINTS) -> np.ndarray:
    """``(k, 2)`` finite ``(recall, precision)`` pairs without consecutive repeats, at most
    ``points`` of them, evenly spaced along the curve, end points kept."""
    xy = np.stack([recall, precision], -1)
    xy = xy[np.isfinite(xy).all(-1)]
    if len(xy) > 1:
        xy = xy[np.concatenate([[True], (np.diff(xy, axis=0) != 0).any(-1)])]
    if len(xy) > points:
        xy = xy[np.unique(np.linspace(0, len(xy) - 1, points).round().astype(int))]
    return xy


def _csv(header: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    w.writerows(rows)
    return buf.getvalue()


def _curve_key(curves: Mapping[str, np.ndarray], key: str, path: Path) -> np.ndarray:
    if key not in curves:
        raise ReportError(f"{path}: no array {key!r}")
    return curves[key]


def _load(e: Entry) -> tuple[dict, dict[str, np.ndarray], Path, Path]:
    mpath, cpath = e.folder / "metrics.json", e.folder / "curves.npz"
    if not cpath.is_file():
        raise ReportError(f"{cpath} is missing")
    return load_metrics(mpath), load_curves(cpath), mpath, cpath


def pr_curves_at(
    entries: Sequence[Entry], step: int | None
) -> tuple[dict[str, tuple[np.ndarray, np.ndarray]], list[tuple[object, ...]], str]:
    """Scene PR curves at 1-based ``step`` (None: each evaluation's final step):
    ``{legend label with the step's AP: (recall, precision)}``, the thinned CSV rows
    ``(variant, recall, precision)``, and the step's description for the title."""
    pr: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    rows: list[tuple[object, ...]] = []
    steps = set()
    for e in entries:
        m, c, mpath, cpath = _load(e)
        precision = _curve_key(c, "scene.precision", cpath)
        recall = _curve_key(c, "scene.recall", cpath)
        T = precision.shape[0]
        t = T if step is None else step
        if not 1 <= t <= T:
            raise ReportError(f"{cpath}: --step {t} outside 1..{T}")
        steps.add(t)
        ap = metric(m, f"scene_ap_step{t}", mpath)
        # from index 1: the bottom bin's threshold 0 predicts every pixel (recall 1 trivially),
        # so a curve ends at the recall of the model's non-zero scores
        r, p = recall[t - 1][1:], precision[t - 1][1:]
        pr[f"{e.name}: AP {100 * ap:.1f} %"] = (r, p)
        rows += [(e.variant, *xy) for xy in thin(r, p).tolist()]
    when = "final step" if step is None else f"step {step}"
    if step is None and len(steps) == 1:
        when += f" (t = {steps.pop()})"
    return pr, rows, when


def calibrations(
    entries: Sequence[Entry],
) -> tuple[dict[str, tuple[dict[str, np.ndarray], float, float]], list[tuple[object, ...]]]:
    """``{title: (calibration bins, ACE, MCE)}`` and the CSV rows
    ``(variant, confidence, accuracy, count)`` of the non-empty bins."""
    out: dict[str, tuple[dict[str, np.ndarray], float, float]] = {}
    rows: list[tuple[object, ...]] = []
    for e in entries:
        m, c, mpath, cpath = _load(e)
        bins = {k: _curve_key(c, f"calibration.{k}", cpath) for k in
                ("bin_accuracy", "bin_confidence", "bin_count")}  # fmt: skip
        out[e.name] = (bins, metric(m, "scene_ace", mpath), metric(m, "scene_mce", mpath))
        acc, conf, count = bins.values()
        rows += [(e.variant, cf, a, int(n)) for a, cf, n in zip(acc, conf, count, strict=True) if n]
    return out, rows


def build_group(
    group: str, found: dict[str, dict[int, Path]], step: int | None, scenarios: int
) -> tuple[dict[str, Figure], dict[str, str]]:
    """The figures ``{name: Figure}`` and CSVs ``{name: text}`` of table ``group``; ``step``:
    1-based future step of the PR curves, None for the final one."""
    entries, missing = group_entries(group, found)
    pr, pr_rows, when = pr_curves_at(entries, step)
    calib, rel_rows = calibrations(entries)
    panels = {
        e.name: [e.folder / "figures" / f"bev_{j:02d}.png" for j in range(scenarios)]
        for e in entries
    }
    for p in (p for paths in panels.values() for p in paths if not p.is_file()):
        progress(f"figures: {p} is missing; its cell is left empty")
    figs = {
        f"pr_{group}": pr_figure(pr, f"{group}: scene occupancy PR at the {when}", missing),
        f"reliability_{group}": reliability_figure(calib, missing),
        f"bev_{group}": bev_grid(panels, scenarios, missing),
    }
    csvs = {
        f"pr_{group}": _csv(("variant", "recall", "precision"), pr_rows),
        f"reliability_{group}": _csv(("variant", "confidence", "accuracy", "count"), rel_rows),
    }
    for e in entries:  # one file per variant: dvc plots draws one series per file
        rows = [r[1:] for r in pr_rows if r[0] == e.variant]
        csvs[f"pr_{group}/{e.variant}"] = _csv(("recall", "precision"), rows)
    return figs, csvs


def save_png(fig: Figure, path: Path) -> None:
    """``fig`` as a PNG at ``path``, atomically; closes the figure."""
    try:
        atomic_write(path, lambda tmp: fig.savefig(tmp, format="png"))
    finally:
        plt.close(fig)


def make_figures(
    eval_dir: Path, out_dir: Path, step: int | None = None, scenarios: int = 2
) -> list[Path]:
    """Write every group's figures and CSVs into ``out_dir``; returns the paths written."""
    found = discover(eval_dir)
    progress(f"figures: {len(found)} variants in {eval_dir}")
    metrics = {
        d: load_metrics(d / "metrics.json") for seeds in found.values() for d in seeds.values()
    }
    check_tree(metrics, found)  # one setting, each file under its own variant
    written = []
    for group in GROUPS:
        figs, csvs = build_group(group, found, step, scenarios)
        for name, text in csvs.items():
            atomic_write_text(out_dir / f"{name}.csv", text)
            written.append(out_dir / f"{name}.csv")
        for name, fig in figs.items():
            save_png(fig, out_dir / f"{name}.png")
            written.append(out_dir / f"{name}.png")
        progress(f"figures: {group}: {', '.join(figs)} -> {out_dir}")
    return written
