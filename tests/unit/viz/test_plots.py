"""The figures render from metric outputs and land as PNG files."""

import numpy as np
import torch

from pedpnp.core.geometry import BEVGrid
from pedpnp.metrics import OccupancyAP, OccupancyCalibration
from pedpnp.viz.plots import evaluation_figures, save_figures


def make_result() -> dict:
    g = torch.Generator().manual_seed(0)
    T = 3
    probs = torch.rand(1, T, 16, 16, generator=g)
    target = torch.rand(1, T, 16, 16, generator=g) < probs
    scene, agg, cal = OccupancyAP(T, 100), OccupancyAP(T, 100), OccupancyCalibration(T, 10)
    scene.update(probs, target)
    agg.update(probs**3, target)
    cal.update(probs, target)
    c = cal.compute()
    ig, sg, ag = BEVGrid(-8, 8, -8, 8, 0.5), BEVGrid(-8, 8, -8, 8, 1.0), BEVGrid.centred(8, 8, 0.5)
    panel = {
        "lidar": np.random.default_rng(0).random((32, 32)) > 0.9,
        "map": np.zeros((2, 32, 32)),
        "gt_boxes": np.array([[0.0, 0.0, 0.3, 0.6, 0.6], [3.0, -2.0, 1.0, 0.6, 0.6]]),
        "gt_future": np.array([[[0.5, 0], [1, 0], [1.5, 0]], [[3, -1.5], [3, -1], [3, -0.5]]]),
        "gt_future_valid": np.ones((2, T), bool),
        "missed": np.array([False, True]),
        "det_boxes": np.array([[0.1, 0.0, 0.2, 0.6, 0.6]]),
        "det_scores": np.array([0.8]),
        "pmf": np.full((1, T, 8, 8), 1 / 64),
        "scene": probs[0].numpy(),
        "agg": (probs[0] ** 3).numpy(),
        "occupancy": target[0].float().numpy(),
        "input_grid": ig,
        "scene_grid": sg,
        "actor_grid": ag,
        "title": "test frame",
    }
    result = {
        "scalars": {
            "scene_avg_map": 0.5,
            "agg_avg_map": 0.4,
            "scene_ace": float(c["ace"]),
            "scene_mce": float(c["mce"]),
        },
        "curves": {
            "scene": scene.curves(),
            "agg": agg.curves(),
            "calibration": {k: c[k] for k in ("bin_accuracy", "bin_confidence", "bin_count")},
        },
        "panels": [panel],
    }
    return result


def test_all_figures_render_to_png(tmp_path) -> None:
    paths = save_figures(evaluation_figures(make_result(), dt=0.5), tmp_path)
    names = sorted(p.name for p in paths)
    assert names == [
        "bev_00.png",
        "pr_agg.png",
        "pr_scene.png",
        "recall_vs_threshold.png",
        "reliability.png",
    ]
    for p in paths:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 5000


def test_a_figure_that_fails_is_left_out_with_a_warning(tmp_path, monkeypatch, caplog) -> None:
    """Figures never fail a run: one that raises while drawing or saving is named and skipped."""
    from pedpnp.viz import plots

    def broken(*args, **kwargs):
        raise OverflowError("cannot convert float infinity to integer")

    monkeypatch.setattr(plots, "bev_panel", broken)
    figs = evaluation_figures(make_result(), dt=0.5)
    assert "bev_00" not in figs and "pr_scene" in figs
    assert "figure bev_00 not drawn: OverflowError" in caplog.text
    monkeypatch.setattr(figs["pr_agg"], "savefig", broken)
    paths = save_figures(figs, tmp_path)
    assert sorted(p.name for p in paths) == [
        "pr_scene.png",
        "recall_vs_threshold.png",
        "reliability.png",
    ]
    assert not (tmp_path / "pr_agg.png").exists() and "figure pr_agg not saved" in caplog.text
