"""The figures stage: figure objects carry one line / panel per variant; files are PNGs."""

from __future__ import annotations

import csv
import json

import matplotlib.pyplot as plt
import numpy as np
import pytest

from pedpnp.cli import figures as figures_cli
from pedpnp.report import figures
from pedpnp.report.evaldir import discover

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def main_group(shared_eval):
    figs, csvs = figures.build_group("main", discover(shared_eval.root), None, 2)
    yield figs, csvs
    for fig in figs.values():
        plt.close(fig)


@pytest.fixture(scope="module")
def ablation_group(shared_eval):
    figs, _ = figures.build_group("ablation", discover(shared_eval.root), None, 2)
    yield figs
    for fig in figs.values():
        plt.close(fig)


def test_pr_plot_has_one_line_per_evaluated_variant(main_group, shared_eval) -> None:
    figs, _ = main_group
    (ax,) = figs["pr_main"].axes
    labels = [ln.get_label() for ln in ax.get_lines()]
    # main rows in the paper's order; social_stgcnn and multipath were not evaluated
    assert [lab.rsplit(" (", 1)[0] for lab in labels] == [
        "STGAT",
        "SpAGNN",
        "DRF-Net",
        "SA-GNN (Ours)",
    ]
    assert "spagnn, seed 3" in labels[1]  # spagnn's first seed is 3
    # final step (t = 3); the legend's AP is metrics.json's scene_ap_step3 = 0.3 + offset
    assert labels[3].endswith("AP 30.0 %") and "final step (t = 3)" in ax.get_title()
    curves = np.load(shared_eval.root / "sagnn" / "seed0" / "curves.npz")
    x, y = ax.get_lines()[3].get_data()
    # without the threshold-0 point (every pixel predicted: recall 1 whatever the model)
    np.testing.assert_array_equal(x, curves["scene.recall"][2][1:])
    np.testing.assert_array_equal(y, curves["scene.precision"][2][1:])
    notes = " ".join(t.get_text() for t in figs["pr_main"].texts)
    assert "not evaluated: SocialSTGCNN (social_stgcnn), MultiPath (multipath)" in notes


def test_pr_step_option(shared_eval) -> None:
    entries, _ = figures.group_entries("ablation", discover(shared_eval.root))
    assert [e.variant for e in entries] == ["fcn", "fcn_coordconv", "sagnn"]
    pr, rows, when = figures.pr_curves_at(entries, step=1)
    assert when == "step 1" and {r[0] for r in rows} == {"fcn", "fcn_coordconv", "sagnn"}
    fcn = np.load(shared_eval.root / "fcn" / "seed0" / "curves.npz")
    recall, precision = next(iter(pr.values()))
    np.testing.assert_array_equal(recall, fcn["scene.recall"][0][1:])
    np.testing.assert_array_equal(precision, fcn["scene.precision"][0][1:])
    assert next(iter(pr)).endswith("AP 11.0 %")  # scene_ap_step1 = 0.1 + offset 0.01
    with pytest.raises(figures.ReportError, match=r"--step 4 outside 1\.\.3"):
        figures.pr_curves_at(entries, step=4)


def test_reliability_grid_one_column_per_variant(main_group) -> None:
    figs, csvs = main_group
    fig = figs["reliability_main"]
    assert len(fig.axes) == 2 * 4
    titles = [ax.get_title() for ax in fig.axes if ax.get_title()]
    assert len(titles) == 4
    # sagnn seed 0: scene_ace = 2.0 + 0 + wobble 0.003 * (2 % 11) = 2.006
    assert titles[3].startswith("SA-GNN (Ours) (sagnn, seed 0)") and "ACE 2.01 %" in titles[3]
    rows = list(csv.DictReader(csvs["reliability_main"].splitlines()))
    assert len(rows) == 4 * 7  # 7 non-empty bins each
    assert {r["variant"] for r in rows} == {"stgat", "spagnn", "drfnet", "sagnn"}


def test_bev_grid_rows_variants_columns_scenarios(ablation_group) -> None:
    fig = ablation_group["bev_ablation"]
    axes = np.array(fig.axes).reshape(3, 2)  # fcn, fcn_coordconv, sagnn x 2 scenarios
    assert [ax.get_ylabel().rsplit(" (", 1)[0] for ax in axes[:, 0]] == [
        "FCN", "FCN+CoordConv", "SA-GNN (Ours)"
    ]  # fmt: skip
    assert [len(ax.images) for ax in axes.ravel()] == [1, 0, 1, 1, 1, 1]  # fcn lacks bev_01
    assert axes[0, 1].texts[0].get_text() == "missing bev_01.png"
    assert axes[0, 0].images[0].get_array().shape[:2] == (20, 40)


def test_make_figures_writes_pngs_and_dvc_csvs(empty_eval, tmp_path, capsys) -> None:
    fe = empty_eval
    for variant in ("stgat", "sagnn", "fcn"):  # a smoke pipeline's few variants
        fe.add(variant, 0, panels=1 if variant == "fcn" else 2)
    out = tmp_path / "figures"
    argv = ["--eval", str(fe.root), "--out", str(out)]
    assert figures_cli.main(argv) == 0
    names = {p.name for p in out.iterdir()}
    for group in figures.GROUPS:
        for kind in ("pr", "reliability", "bev"):
            assert (out / f"{kind}_{group}.png").read_bytes()[:8] == PNG
        assert f"pr_{group}.csv" in names and f"reliability_{group}.csv" in names
    assert len(names) == 12  # 10 files, 2 per-variant folders, nothing temporary left behind
    with (out / "pr_main.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == ["variant", "recall", "precision"]
    assert {r["variant"] for r in rows} == {"stgat", "sagnn"}
    assert 2 < len(rows) <= 2 * figures.CSV_POINTS
    assert sorted(p.name for p in (out / "pr_ablation").iterdir()) == ["fcn.csv", "sagnn.csv"]
    with (out / "pr_main" / "sagnn.csv").open() as f:
        sagnn = list(csv.DictReader(f))
    assert [list(r.values()) for r in sagnn] == [
        [r["recall"], r["precision"]] for r in rows if r["variant"] == "sagnn"
    ]
    assert "fcn/seed0/figures/bev_01.png is missing" in capsys.readouterr().err


def test_missing_curves_is_an_error_naming_it(fake_eval, tmp_path, capsys) -> None:
    (fake_eval.root / "stgat" / "seed0" / "curves.npz").unlink()
    argv = ["--eval", str(fake_eval.root), "--out", str(tmp_path / "f")]
    assert figures_cli.main(argv) == 2
    assert "stgat/seed0/curves.npz is missing" in capsys.readouterr().err


def test_thin_keeps_ends_and_drops_repeats() -> None:
    recall = np.concatenate([np.linspace(1, 0, 10000), [np.nan]])
    precision = np.concatenate([np.linspace(0.1, 1, 10000), [np.nan]])
    xy = figures.thin(recall, precision)
    assert len(xy) == figures.CSV_POINTS
    np.testing.assert_array_equal(xy[[0, -1]], [[1, 0.1], [0, 1]])
    flat = figures.thin(np.array([1.0, 1.0, 1.0, 0.5]), np.array([0.2, 0.2, 0.2, 0.4]))
    np.testing.assert_array_equal(flat, [[1.0, 0.2], [0.5, 0.4]])


def test_a_tree_of_mixed_settings_is_refused(fake_eval, tmp_path, capsys) -> None:
    path = fake_eval.root / "stgat" / "seed0" / "metrics.json"
    path.write_text(json.dumps({**json.loads(path.read_text()), "dt": 0.4}))
    argv = ["--eval", str(fake_eval.root), "--out", str(tmp_path / "f")]
    assert figures_cli.main(argv) == 2
    err = capsys.readouterr().err
    assert "the evaluations disagree on dt" in err and f"0.4 in {path}" in err
    assert not (tmp_path / "f").exists()  # refused before anything is drawn
