"""The leave-one-file-out table on a hand-made evaluation tree."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from scipy import stats

from pedpnp.cli import holdout as holdout_cli
from pedpnp.report.holdout import COLUMNS, COUNTS, build_holdout, make_holdout

FOLDS = ("crowds_zara01", "students003", "uni_examples")


def fake_metrics(exp: str, i: int) -> dict:
    """Model values grow with the fold index; the reference's by a different law, so the
    model - reference differences vary between folds (a real paired test)."""
    base = {"fcn": 2.0, "sagnn": 1.0}[exp]
    out: dict = {"schema": "pedpnp.metrics/1", "split": "test"}
    for c in COLUMNS:
        out[f"motion_{c.key}"] = base + 0.5 * i
        out[f"reference_cv_{c.key}"] = 0.8 + 0.1 * i**2
    out |= {"motion_ade_stationary": 3.0 + i, "motion_fde_stationary": 6.0 + i * i}
    out |= {"motion_count": 10.0 + i, "motion_pairs": 100.0 + i, "motion_pairs_outside": 5.0}
    out |= {"reference_cv_count": 9.0, "reference_cv_pairs": 90.0, "reference_cv_pairs_outside": 4}
    return out


@pytest.fixture()
def tree(tmp_path: Path) -> Path:
    root = tmp_path / "eval"
    for exp in ("sagnn", "fcn"):
        for i, fold in enumerate(FOLDS):
            d = root / exp / fold
            d.mkdir(parents=True)
            (d / "metrics.json").write_text(json.dumps(fake_metrics(exp, i)))
    return root


def test_reads_every_fold_and_orders_models(tree: Path) -> None:
    h = build_holdout(tree)
    assert h.folds == sorted(FOLDS) and h.experiments == ["fcn", "sagnn"]
    assert h.values["model"]["sagnn"]["students003"]["ade_argmax"] == 1.5
    assert h.values["cv"]["fcn"]["uni_examples"]["fde_mean"] == pytest.approx(1.2)
    stationary = h.values["stationary"]["fcn"]["uni_examples"]
    assert stationary["fde_argmax"] == stationary["fde_mean"] == 10.0  # 6 + 2**2
    assert math.isnan(stationary["nll"])  # no pmf
    assert {k for k, _ in COUNTS} <= set(h.values["model"]["fcn"]["crowds_zara01"])


def test_tables_and_flat_metrics(tree: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    make_holdout(tree, out)
    md = (out / "holdout.md").read_text()
    # per fold: a model row then its reference row, with the pairs and off-grid share
    assert "| students003 | SA-GNN | 1.50 |" in md
    assert "| students003 | CV on SA-GNN's pairs | 0.90 |" in md
    assert "| students003 | stationary on SA-GNN's pairs | — | — | 4.00 | 7.00 | 4.00 |" in md
    assert "| 11 | 101 | 5 (5.0 %) |" in md
    flat = json.loads((out / "metrics.json").read_text())
    model = [1.0 + 0.5 * i for i in range(3)]
    ref = [0.8 + 0.1 * i**2 for i in range(3)]
    assert flat["sagnn/ade_argmax_mean"] == pytest.approx(1.5)
    assert flat["sagnn_cv/ade_argmax_mean"] == pytest.approx(sum(ref) / 3)
    assert flat["sagnn/ade_argmax_p_cv"] == pytest.approx(stats.ttest_rel(model, ref).pvalue)
    still = [3.0 + i for i in range(3)]
    assert flat["sagnn/ade_argmax_delta_stationary"] == pytest.approx(1.5 - 4.0)
    want = stats.ttest_rel(model, still).pvalue
    assert flat["sagnn/ade_argmax_p_stationary"] == pytest.approx(want)
    assert flat["sagnn_stationary/ade_mean_mean"] == pytest.approx(sum(still) / 3)
    assert flat["fcn/n_folds"] == 3.0
    lines = (out / "holdout.csv").read_text().splitlines()
    assert len(lines) == 1 + 3 * 2 * 3  # header, folds x experiments x (model, CV, stationary)


def test_errors_name_the_file(tree: Path, tmp_path: Path, capsys) -> None:
    bad = tree / "fcn" / "students003" / "metrics.json"
    data = json.loads(bad.read_text())
    del data["reference_cv_fde_mean"]
    bad.write_text(json.dumps(data))
    assert holdout_cli.main(["--eval", str(tree), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert str(bad) in err and "reference_cv_fde_mean" in err and len(err.splitlines()) == 1
    bad.unlink()
    assert holdout_cli.main(["--eval", str(tree), "--out", str(tmp_path / "o")]) == 2
    assert "metrics.json is missing" in capsys.readouterr().err
    assert holdout_cli.main(["--eval", str(tmp_path / "none"), "--out", str(tmp_path)]) == 2


def test_a_fold_of_another_model_or_horizon_is_refused(tree: Path, tmp_path: Path, capsys) -> None:
    argv = ["--eval", str(tree), "--out", str(tmp_path / "o")]
    path = next(tree.glob("sagnn/*/metrics.json"))
    m = json.loads(path.read_text())
    path.write_text(json.dumps({**m, "experiment": "fcn"}))
    assert holdout_cli.main(argv) == 2
    assert f"{path}: evaluated as experiment 'fcn', filed under sagnn" in capsys.readouterr().err
    for other in tree.glob("*/*/metrics.json"):  # every fold: 12 steps
        other.write_text(json.dumps({**json.loads(other.read_text()), "num_steps": 12}))
    path.write_text(json.dumps({**m, "num_steps": 6}))
    assert holdout_cli.main(argv) == 2
    assert "the evaluations disagree on num_steps" in capsys.readouterr().err
