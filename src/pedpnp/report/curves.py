"""``python -m pedpnp.cli.curves --experiment curves --out docs/results/curves``: learning curves.

Reads every FINISHED run of an MLflow experiment (one per ``experiment`` tag and ``loss.reduction``;
the newest wins) and plots validation metrics against optimiser steps, one line per variant:

* scene Avg. mAP (solid) and P_agg Avg. mAP (dashed) of the same run: whether the scene node
  adds to the per-actor forecasts it is handed;
* scene ACE (percent), motion NLL at the operating point (nats), and the scene output's mean
  probability on the pedestrians the detector missed (solid; P_agg dashed);
* a dotted line where scheduled sampling reaches detections only (``train/gt_share`` = 0).

Writes ``<out>/curves.png`` and ``<out>/curves.csv`` (``variant,run_id,step,key,value``)::

    python -m pedpnp.train -m model=fcn,sagnn,spagnn scale=cpu experiment_name=curves \\
        +trainer.val_check_interval=0.5
    python -m pedpnp.cli.curves --experiment curves --out docs/results/curves
"""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
from matplotlib.figure import Figure

from pedpnp.core.io import atomic_write, atomic_write_text
from pedpnp.report.evaldir import ReportError, existing_store

#: ``(panel title, [(metric key, line style)], scale)``
PANELS: tuple[tuple[str, tuple[tuple[str, str], ...], float], ...] = (
    (
        "scene (—) and P_agg (--) Avg. mAP, %",
        (("val/scene_avg_map", "-"), ("val/agg_avg_map", "--")),
        100.0,
    ),
    ("scene ACE, %", (("val/scene_ace", "-"),), 1.0),
    ("motion NLL at the operating point, nats", (("val/motion_nll", "-"),), 1.0),
    (
        "mean probability on missed pedestrians: scene (—), P_agg (--)",
        (("val/missed_scene_prob", "-"), ("val/missed_agg_prob", "--")),
        1.0,
    ),
)
KEYS = (*(key for _, lines, _ in PANELS for key, _ in lines), "train/gt_share")


def histories(tracking_uri: str, experiment: str) -> dict[str, dict[str, Any]]:
    """``{variant: {"run_id": ..., key: [(step, value), ...]}}`` of the newest finished run of
    each variant."""
    from pedpnp.core.mlflow_store import open_client

    client = open_client(existing_store(tracking_uri))
    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        names = [e.name for e in client.search_experiments()]
        raise ReportError(f"no experiment {experiment!r} in {tracking_uri}; found: {names}")
    runs = client.search_runs([exp.experiment_id], "attributes.status = 'FINISHED'")
    out: dict[str, dict[str, Any]] = {}
    for run in sorted(runs, key=lambda r: r.info.start_time or 0, reverse=True):
        tags = run.data.tags
        variant = tags.get("experiment", tags.get("variant"))  # "variant": runs before the rename
        reduction = run.data.params.get("loss.reduction", "mean")
        if variant is not None and reduction != "mean":
            variant = f"{variant} (loss {reduction})"
        if variant is None or variant in out or "val/scene_avg_map" not in run.data.metrics:
            continue
        entry: dict[str, Any] = {"run_id": run.info.run_id}
        for key in KEYS:
            hist = client.get_metric_history(run.info.run_id, key)
            entry[key] = sorted((m.step, m.value) for m in hist)
        out[variant] = entry
    if not out:
        raise ReportError(f"experiment {experiment!r} has no finished run with validation metrics")
    return out


def figure(curves: dict[str, dict[str, Any]], title: str = "") -> Figure:
    """One panel per :data:`PANELS` entry, one colour per variant."""
    fig, axes = plt.subplots(2, 2, figsize=(10.5, 7.5))
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    # the first logged step at which every run trains on detections only (scheduled sampling)
    zero = [min((s for s, v in e.get("train/gt_share", []) if v == 0.0), default=None)
            for e in curves.values()]  # fmt: skip
    for ax, (name, lines, scale) in zip(axes.flat, PANELS, strict=True):
        for step in sorted({z for z in zero if z is not None}):
            ax.axvline(step, color="grey", ls=":", lw=1)
        for i, (variant, entry) in enumerate(sorted(curves.items())):
            for key, style in lines:
                pts = [(s, v * scale) for s, v in entry.get(key, []) if math.isfinite(v)]
                if pts:
                    xs, ys = zip(*pts, strict=True)
                    label = variant if style == "-" else None
                    ax.plot(xs, ys, style, color=colours[i % len(colours)], label=label, marker=".")
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("optimiser step")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8, title="dotted line: detections only", title_fontsize=7)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig


def write(curves: dict[str, dict[str, Any]], out: Path, title: str = "") -> list[Path]:
    """``curves.csv`` and ``curves.png`` in ``out``; returns their paths."""
    out.mkdir(parents=True, exist_ok=True)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["variant", "run_id", "step", "key", "value"])
    for variant, entry in sorted(curves.items()):
        for key in KEYS:
            for step, value in entry.get(key, []):
                w.writerow([variant, entry["run_id"], step, key, f"{value:.6g}"])
    atomic_write_text(out / "curves.csv", buf.getvalue())
    fig = figure(curves, title)
    atomic_write(out / "curves.png", lambda tmp: fig.savefig(tmp, dpi=110))
    plt.close(fig)
    return [out / "curves.csv", out / "curves.png"]
