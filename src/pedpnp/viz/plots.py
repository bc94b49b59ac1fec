"""Figures of the paper from evaluation results: PR curves, reliability diagram, recall vs
threshold, BEV qualitative panels. matplotlib with the Agg backend (no display needed).

Every function returns a ``matplotlib.figure.Figure``; :func:`evaluation_figures` builds them all
from ``PnPModule.results[stage]`` (``{"scalars", "curves", "panels"}``) and :func:`save_figures`
writes PNGs. BEV images follow the grid convention of :mod:`pedpnp.core.geometry`: ``imshow(...,
origin="lower", extent=(x_min, x_max, y_min, y_max))`` puts x (forward) right and y (left) up.

``python -m pedpnp.viz.plots`` is not an entry point of its own; figures come from
``python -m pedpnp.evaluate`` and from training (``metrics.figures_every_n_epochs``).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.axes import Axes
from matplotlib.colors import to_rgba
from matplotlib.figure import Figure
from matplotlib.patches import Polygon

from pedpnp.core.geometry import BEVGrid

log = logging.getLogger(__name__)


def _np(x: Any) -> np.ndarray:
    return x.detach().cpu().numpy() if hasattr(x, "detach") else np.asarray(x)


def _step_label(t: int, dt: float | None) -> str:
    return f"{(t + 1) * dt:g} s" if dt else f"step {t + 1}"


def pr_curves(curves: dict[str, Any], title: str, dt: float | None = None) -> Figure:
    """Precision vs recall, one line per future step, from :meth:`OccupancyAP.curves`; without the
    threshold-0 point (every pixel predicted), so a curve ends at the recall of non-zero scores."""
    precision, recall = _np(curves["precision"])[:, 1:], _np(curves["recall"])[:, 1:]
    T = precision.shape[0]
    colours = plt.cm.viridis(np.linspace(0, 1, max(T, 2)))
    fig, ax = plt.subplots(figsize=(5, 4.2), dpi=100)
    for t in range(T):
        ax.plot(recall[t], precision[t], color=colours[t], label=_step_label(t, dt), lw=1.5)
    ax.set(xlabel="recall", ylabel="precision", xlim=(0, 1), ylim=(0, 1.02), title=title)
    ax.grid(alpha=0.3)
    ax.legend(title="horizon", fontsize=7, loc="upper right")
    fig.tight_layout()
    return fig


def reliability_diagram(
    calibration: dict[str, Any], ace: float, mce: float, axes: Sequence[Axes] | None = None
) -> Figure:
    """Observed occupancy frequency vs mean predicted probability per equal-width bin, pooled over
    steps, with the bins' pixel counts below (log scale). ``axes`` (diagram, counts): draw into
    those, e.g. one column of a comparison grid (``pedpnp.report.figures``), instead of a new
    figure."""
    acc, conf = _np(calibration["bin_accuracy"]), _np(calibration["bin_confidence"])
    count = _np(calibration["bin_count"]).astype(float)
    nb = acc.shape[0]
    edges = np.linspace(0, 1, nb + 1)
    centres = (edges[:-1] + edges[1:]) / 2
    if axes is None:
        fig, (ax, ax2) = plt.subplots(
            2, 1, figsize=(4.5, 5.5), dpi=100, sharex=True, gridspec_kw={"height_ratios": [3, 1]}
        )
    else:
        ax, ax2 = axes
        fig = ax.figure
    filled = count > 0
    ax.bar(centres[filled], acc[filled], width=1 / nb, edgecolor="k", color="tab:blue",
           alpha=0.8, label="observed frequency")  # fmt: skip
    ax.bar(centres[filled], (conf - acc)[filled], bottom=acc[filled], width=1 / nb,
           color="tab:red", alpha=0.35, edgecolor="tab:red", label="gap to confidence")  # fmt: skip
    ax.plot([0, 1], [0, 1], "k--", lw=1, label="perfect calibration")
    ax.set(ylabel="observed occupancy frequency", xlim=(0, 1), ylim=(0, 1))
    ax.set_title(f"scene occupancy reliability\nACE {ace:.2f} %  MCE {mce:.2f} %")
    ax.legend(fontsize=7, loc="upper left")
    ax2.bar(centres, np.maximum(count, 1e-1), width=1 / nb, color="grey", edgecolor="k")
    ax2.set(yscale="log", xlabel="predicted probability (bin)", ylabel="pixels")
    if axes is None:
        fig.tight_layout()
    return fig


def recall_vs_threshold(curves: dict[str, Any], dt: float | None = None) -> Figure:
    """Recall of scene occupancy and of the aggregated actor forecasts ``P_agg`` vs threshold,
    at the first and last steps (the paper: actor-only models do not reach 100 % recall)."""
    fig, ax = plt.subplots(figsize=(5, 4), dpi=100)
    for name, style in (("scene", "-"), ("agg", "--")):
        c = curves[name]
        thr, rec = _np(c["thresholds"]), _np(c["recall"])
        T = rec.shape[0]
        for t, colour in ((0, "tab:blue"), (T - 1, "tab:orange")):
            label = f"{'scene occupancy' if name == 'scene' else 'aggregated actors'}, "
            ax.plot(thr, rec[t], style, color=colour, label=label + _step_label(t, dt))
    ax.set(xscale="log", xlim=(1e-7, 1), ylim=(0, 1.02), xlabel="probability threshold",
           ylabel="recall of occupied pixels", title="recall vs threshold")  # fmt: skip
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def _box_corners(boxes: np.ndarray) -> np.ndarray:
    """``(N, 5)`` x, y, heading, length, width -> ``(N, 4, 2)`` corners."""
    x, y, h, length, width = (boxes[:, i] for i in range(5))
    c, s = np.cos(h), np.sin(h)
    dx = np.array([1, 1, -1, -1])[None] * length[:, None] / 2
    dy = np.array([1, -1, -1, 1])[None] * width[:, None] / 2
    return np.stack([x[:, None] + c[:, None] * dx - s[:, None] * dy,
                     y[:, None] + s[:, None] * dx + c[:, None] * dy], -1)  # fmt: skip


def _extent(g: BEVGrid) -> tuple[float, float, float, float]:
    return (g.x_min, g.x_max, g.y_min, g.y_max)


def _horizon_overlay(maps: np.ndarray, colours: np.ndarray) -> np.ndarray:
    """``(T, H, W)`` probabilities -> ``(H, W, 4)`` RGBA: each step in its colour, alpha by its
    probability relative to the frame's maximum, later steps drawn over earlier ones."""
    T, H, W = maps.shape
    out = np.zeros((H, W, 4))
    scale = max(float(maps.max()), 1e-6)
    for t in range(T):
        a = np.clip(maps[t] / scale, 0, 1)[..., None]
        rgb = np.asarray(colours[t][:3])[None, None]
        out[..., :3] = out[..., :3] * (1 - a) + rgb * a
        out[..., 3:] = out[..., 3:] * (1 - a) + a
    return out


def bev_panel(panel: dict[str, Any], dt: float | None = None) -> Figure:
    """One frame in three views sharing the ego BEV axes (x forward right, y left up).

    (a) LiDAR (grey: any return in the cell, ground included) over the map (pale colours), ground-truth boxes (green) with their future
    centroids, detections (red, labelled with score), missed pedestrians (magenta crosses);
    (b) the detected actors' forecasts ``P_agg`` coloured by horizon (viridis: early dark, late
    yellow) with the true futures; (c) the scene-occupancy forecast (max over steps) with missed
    pedestrians' futures.
    """
    ig, sg = panel["input_grid"], panel["scene_grid"]
    T = panel["scene"].shape[0]
    colours = plt.cm.viridis(np.linspace(0, 1, max(T, 2)))
    fig, axes = plt.subplots(1, 3, figsize=(15, 5.2), dpi=100, sharex=True, sharey=True)
    mp = panel["map"]
    if mp.shape[0]:
        tint = plt.cm.Pastel1(np.arange(mp.shape[0]) % 9)[:, :3]
        rgb = 1.0 - 0.6 * np.clip(np.einsum("mhw,mc->hwc", mp, 1.0 - tint), 0, 1)
    else:
        rgb = np.ones((*ig.shape, 3))
    lidar = np.clip(panel["lidar"], 0, 1)[..., None]
    axes[0].imshow(rgb * (1 - 0.6 * lidar), origin="lower", extent=_extent(ig))
    axes[1].imshow(_horizon_overlay(panel["agg"], colours), origin="lower", extent=_extent(sg))
    scene_max = panel["scene"].max(0)
    im = axes[2].imshow(scene_max, origin="lower", extent=_extent(sg), cmap="magma",
                        vmin=0, vmax=max(float(scene_max.max()), 1e-3))  # fmt: skip
    fig.colorbar(im, ax=axes[2], fraction=0.046, label="P(occupied), max over horizon")
    gt, fut, val = panel["gt_boxes"], panel["gt_future"], panel["gt_future_valid"].astype(bool)
    missed = panel["missed"].astype(bool)
    for n in range(gt.shape[0]):
        corners = _box_corners(gt[n : n + 1])[0]
        axes[0].add_patch(Polygon(corners, closed=True, fill=False, ec="tab:green", lw=1.2))
        f = fut[n][val[n]]
        for ax in axes[:2]:
            ax.plot(*np.concatenate([gt[n : n + 1, :2], f]).T, "-", color="tab:green", lw=0.8)
        axes[1].scatter(f[:, 0], f[:, 1], c=colours[: T][val[n]], s=8, edgecolors="k",
                        linewidths=0.3, zorder=3)  # fmt: skip
        if missed[n]:
            for ax in axes:
                ax.plot(*gt[n, :2], "x", color="magenta", ms=9, mew=2, zorder=4)
            axes[2].plot(*f.T, ".", color="magenta", ms=4)
    det, scores = panel["det_boxes"], panel["det_scores"]
    for k in range(det.shape[0]):
        corners = _box_corners(det[k : k + 1])[0]
        for ax in axes[:2]:
            ax.add_patch(Polygon(corners, closed=True, fill=False, ec="red", lw=1.0))
        axes[0].text(det[k, 0], det[k, 1] + 0.5, f"{scores[k]:.2f}", color="red", fontsize=6)
    handles = [
        plt.Line2D([], [], color="tab:green", label="ground truth + future"),
        plt.Line2D([], [], color="red", label="detection (score)"),
        plt.Line2D([], [], color="magenta", marker="x", ls="", label="missed pedestrian"),
    ]
    handles += [plt.Line2D([], [], color=to_rgba(colours[t]), lw=4, label=_step_label(t, dt))
                for t in range(T)]  # fmt: skip
    fig.legend(handles=handles, fontsize=8, loc="lower center", ncol=len(handles), frameon=False)
    titles = ("LiDAR, map, ground truth, detections", "actor forecasts (P_agg) by horizon",
              "scene occupancy forecast")  # fmt: skip
    for ax, t in zip(axes, titles, strict=True):
        ax.set(title=t, xlabel="x (m, forward)", xlim=(ig.x_min, ig.x_max),
               ylim=(ig.y_min, ig.y_max), aspect="equal")  # fmt: skip
    axes[0].set_ylabel("y (m, left)")
    fig.suptitle(panel.get("title", ""))
    fig.tight_layout(rect=(0, 0.06, 1, 0.96))
    return fig


def evaluation_figures(result: dict[str, Any], dt: float | None = None) -> dict[str, Figure]:
    """All figures of one evaluation: ``{name: Figure}`` with names ``pr_scene``, ``pr_agg``,
    ``reliability``, ``recall_vs_threshold``, ``bev_00``, ``bev_01``, ...

    A figure that fails to draw (odd values from a diverged model, a matplotlib limit) is left
    out with one warning naming it: figures never fail a run."""
    s, c = result["scalars"], result["curves"]
    builders: dict[str, Callable[[], Figure]] = {
        "pr_scene": lambda: pr_curves(
            c["scene"], f"scene occupancy PR (mAP {s['scene_avg_map']:.3f})", dt
        ),
        "pr_agg": lambda: pr_curves(
            c["agg"], f"aggregated actor forecasts PR (mAP {s['agg_avg_map']:.3f})", dt
        ),
        "reliability": lambda: reliability_diagram(
            c["calibration"], s["scene_ace"], s["scene_mce"]
        ),
        "recall_vs_threshold": lambda: recall_vs_threshold(c, dt),
    }
    for i, panel in enumerate(result.get("panels", [])):
        builders[f"bev_{i:02d}"] = lambda panel=panel: bev_panel(panel, dt)
    figs = {}
    for name, build in builders.items():
        try:
            figs[name] = build()
        except Exception as err:
            plt.close("all")
            log.warning("figure %s not drawn: %s: %s", name, type(err).__name__, err)
    return figs


def save_figures(figs: dict[str, Figure], out_dir: str | Path) -> list[Path]:
    """Write each figure as ``out_dir/<name>.png`` and close it; returns the paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, fig in figs.items():
        path = out / f"{name}.png"
        try:
            fig.savefig(path)
            paths.append(path)
        except Exception as err:
            path.unlink(missing_ok=True)
            log.warning("figure %s not saved: %s: %s", name, type(err).__name__, err)
        finally:
            plt.close(fig)
    return paths
