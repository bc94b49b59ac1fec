"""The tables stage on the fake evaluation tree of conftest.py (numbers checked by hand)."""

from __future__ import annotations

import csv
import dataclasses
import json
import re
import shutil
import statistics
from pathlib import Path

import numpy as np
import pytest
from scipy import stats
from tests.helpers.paths import PAPER
from tests.unit.report.conftest import metrics_for

from pedpnp.cli import tables as tables_cli
from pedpnp.core.results import write_bootstrap
from pedpnp.report import tables
from pedpnp.report.spec import TABLE_SETS, TABLES


@pytest.fixture(scope="module")
def built(shared_eval):
    out = shared_eval.root.parent / "tables"
    results = tables.make_tables(shared_eval.root, out, shared_eval.paper)
    return out, {r.spec.name: r for r in results}


def md_rows(path: Path) -> dict[str, list[str]]:
    """First Markdown table of ``path`` as ``{first cell: cells}``."""
    lines = path.read_text().split("\n\n")[1].splitlines()
    header = [c.strip() for c in lines[0].strip("|").split("|")]
    rows = {}
    for line in lines[2:]:
        cells = [c.strip() for c in line.strip("|").split("|")]
        assert len(cells) == len(header)
        rows[cells[0] if cells[0][0].isalpha() else " ".join(cells[:4])] = cells
    rows["header"] = header
    return rows


def test_every_table_and_metrics_file_is_written(built) -> None:
    out, _ = built
    names = {p.name for p in out.iterdir()}
    expect = {f"{s.name}.{ext}" for s in TABLES for ext in ("md", "tex", "csv")}
    assert names == expect | {"metrics.json"}  # no temporary file left behind


def test_cells_are_mean_pm_sample_std_in_percent(built) -> None:
    out, _ = built
    rows = md_rows(out / "ablation.md")
    col = rows["header"].index("Avg. mAP")
    assert rows["SA-GNN (Ours)"][col] == "32.00 ± 2.00"  # .30 .32 .34
    assert rows["FCN"][col] == "27.00 ± 2.65"  # .25 .26 .30: std = sqrt(7) / 100
    assert rows["FCN+CoordConv"][col] == "28.00"  # one seed: the mean alone
    assert rows["FCN+CoordConv"][rows["header"].index("n")] == "1"
    main = md_rows(out / "main.md")
    assert main["STGAT"][col] == "12.00 ± 2.83"  # .10 .14
    assert main["SpAGNN"][col] == "21.00 ± 1.41"  # seeds 3 and 4
    nll = main["header"].index("NLL")
    # drfnet: NLL null at seed 0; seeds 1, 2: 4.0 + 0.1 s + 0.05 + wobble (0.009, 0.030)
    assert main["DRF-Net"][nll] == "4.22 ± 0.09 (n=2)"  # 4.159, 4.280


def test_paper_numbers_sit_in_their_rows(built) -> None:
    out, _ = built
    main = md_rows(out / "main.md")
    pc = main["header"].index("paper Avg. mAP")
    paper = {"STGAT": "17.63", "MultiPath": "35.09", "DRF-Net": "32.00", "SA-GNN (Ours)": "37.69"}
    for label, value in paper.items():
        assert main[label][pc] == value
    assert main["SA-GNN (Ours)"][main["header"].index("paper MinRMSE@25")] == "0.73"
    lam = md_rows(out / "lambdas.md")
    det = lam["header"].index("paper det mAP@0.3m")
    assert lam["1 1 0.5 1"][det] == "74.58"
    assert lam["1 1 1 0.5"][lam["header"].index("paper ACE")] == "1.21"
    ss = md_rows(out / "scheduled_sampling.md")
    assert ss["SA-GNN w/o SS"][ss["header"].index("paper ACE")] == "28.96"
    # the paper's order, the evaluated λ rows filled by their variants
    assert [k for k in main if k != "header"] == [r.label for r in TABLES[0].rows]
    assert lam["1 1 1 1"][4] == "sagnn_w1-1-1-1" and lam["1 1 1 0.5"][4] == "sagnn"


def test_missing_variants_are_dashes_and_footnoted(built) -> None:
    out, _ = built
    main = md_rows(out / "main.md")
    ours = main["header"].index("MCE")
    assert main["MultiPath"][1 : ours + 1] == ["—"] * ours
    assert main["MultiPath"][main["header"].index("paper MCE")] == "18.70"
    text = (out / "main.md").read_text()
    assert "Not evaluated" in text and "SocialSTGCNN (`social_stgcnn`)" in text
    assert "MultiPath (`multipath`)" in text and "STGAT (`stgat`)" not in text


def test_p_values_are_scipys(built) -> None:
    out, res = built
    flat = json.loads((out / "metrics.json").read_text())
    ref = [0.30, 0.32, 0.34]
    paired = stats.ttest_rel([0.25, 0.26, 0.30], ref).pvalue
    assert flat["ablation/fcn/scene_avg_map_p"] == pytest.approx(paired, rel=1e-12)
    assert flat["ablation/fcn/scene_avg_map_delta"] == pytest.approx(-5.0)
    two = stats.ttest_rel([0.10, 0.14], ref[:2]).pvalue  # common seeds 0, 1
    assert flat["main/stgat/scene_avg_map_p"] == pytest.approx(two, rel=1e-12)
    welch = stats.ttest_ind([0.20, 0.22], ref, equal_var=False).pvalue  # seeds 3, 4 vs 0-2
    assert flat["main/spagnn/scene_avg_map_p"] == pytest.approx(welch, rel=1e-12)
    assert res["main"].rows[2].tests["scene_avg_map"].method == "Welch t"
    assert "ablation/fcn_coordconv/scene_avg_map_p" not in flat  # one seed: no test
    md = (out / "ablation.md").read_text()
    assert f"Δ -5.00, p={paired:.3g}" in md and "n/a: one seed" in md
    # Holm within the table's family (every row-vs-reference p of the ablation table), computed
    # here from the definition: the i-th smallest of m times (m - i + 1), running max, cap 1
    family = {k: v for k, v in flat.items() if k.startswith("ablation/") and k.endswith("_p")}
    ranked = sorted(family, key=family.get)
    adjusted, top = {}, 0.0
    for i, k in enumerate(ranked):
        top = max(top, min(1.0, family[k] * (len(ranked) - i)))
        adjusted[k] = top
    for k, v in adjusted.items():
        assert flat[k + "_holm"] == pytest.approx(v, rel=1e-12), k
    holm_fcn = adjusted["ablation/fcn/scene_avg_map_p"]
    assert len(family) > 1 and holm_fcn > paired  # the adjustment did something
    assert f"Δ -5.00, p={paired:.3g}, Holm {holm_fcn:.3g}" in md
    assert f"family of {len(family)} row-vs-reference tests" in md
    if holm_fcn < 0.05:
        assert f"FCN Avg. mAP (Holm p={holm_fcn:.3g})" in md
    else:
        assert "FCN Avg. mAP (Holm" not in md
    ss = stats.ttest_rel([0.36, 0.40], [0.30, 0.32]).pvalue  # sagnn_no_ss vs sagnn (with SS)
    assert ss > 0.05
    ss_family = [
        v for k, v in flat.items() if k.startswith("scheduled_sampling/") and k.endswith("_p")
    ]
    ss_holm = flat["scheduled_sampling/sagnn_no_ss/scene_avg_map_p_holm"]
    assert ss_holm >= ss and len(ss_family) > 1
    text = (out / "scheduled_sampling.md").read_text()
    assert f"Δ +7.00, p={ss:.3g}, Holm {ss_holm:.3g} (n.s.)" in text


def test_flat_metrics_for_dvc(built) -> None:
    out, _ = built
    flat = json.loads((out / "metrics.json").read_text())
    assert flat["main/sagnn/scene_avg_map_mean"] == pytest.approx(32.0)
    assert flat["main/sagnn/scene_avg_map_std"] == pytest.approx(2.0)
    assert flat["main/sagnn/n_seeds"] == 3
    assert flat["lambdas/sagnn_w1-1-1-1/det_ap_0.5_n"] == 3
    assert "ablation/fcn_coordconv/scene_avg_map_std" not in flat  # undefined with one seed
    assert not any(k.startswith("main/multipath/") or "/extra/" in k for k in flat)
    assert all(isinstance(v, float | int) for v in flat.values())


def _tabulars(tex: str) -> list[tuple[str, list[str]]]:
    """``(column spec, body lines)`` of every tabular in ``tex``."""
    found = re.findall(r"\\begin\{tabular\}\{([^}]*)\}\n(.*?)\\end\{tabular\}", tex, re.S)
    return [(spec, body.splitlines()) for spec, body in found]


def _width(line: str) -> int:
    """Columns a LaTeX row spans (unescaped ``&`` + 1, ``\\multicolumn{k}`` counting k)."""
    cells = re.split(r"(?<!\\)&", line)
    spans = [int(m[1]) if (m := re.search(r"\\multicolumn\{(\d+)\}", c)) else 1 for c in cells]
    return sum(spans)


@pytest.mark.parametrize(("name", "ncols"), [("main", 19), ("lambdas", 20), ("ablation", 19)])
def test_latex_structure(built, name: str, ncols: int) -> None:
    out, _ = built
    tex = (out / f"{name}.tex").read_text()
    assert tex.count(r"\begin{table*}") == tex.count(r"\end{table*}") == 2
    (spec, body), (sig_spec, sig_body) = _tabulars(tex)
    assert len(re.findall(r"[lcr]", spec)) == ncols
    rows = [ln for ln in body if ln.endswith(r"\\")]
    n_rows = len(next(s for s in TABLES if s.name == name).rows)
    assert len(rows) == 2 + n_rows  # two header lines, the paper's rows
    assert all(_width(ln) == ncols for ln in rows)
    sig_rows = [ln for ln in sig_body if ln.endswith(r"\\")]
    assert len(sig_rows) >= 2 and all(
        _width(ln) == len(re.findall(r"[lcr]", sig_spec)) for ln in sig_rows
    )
    assert not any(re.search(r"(?<!\\)_", ln) for ln in rows[2:])  # variant names escaped
    assert "±" not in tex and "—" not in tex and r"$\pm$" in tex


def test_csv_parses_back(built) -> None:
    out, _ = built
    with (out / "ablation.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [r["row"] for r in rows] == [r.label for r in TABLES[1].rows]
    fcn = rows[0]
    assert fcn["variant"] == "fcn" and fcn["n_seeds"] == "3"
    assert float(fcn["scene_avg_map_mean"]) == pytest.approx(27.0)
    assert float(fcn["scene_avg_map_std"]) == pytest.approx(7**0.5)
    assert float(fcn["scene_avg_map_paper"]) == 32.84
    missing = rows[2]
    assert missing["variant"] == "" and missing["scene_avg_map_mean"] == ""
    assert missing["scene_avg_map_paper"] == "34.02"
    with (out / "lambdas.csv").open() as f:
        lam = list(csv.DictReader(f))
    assert [(r["lambda3"], r["lambda4"]) for r in lam] == [
        ("1.0", "1.0"), ("0.5", "1.0"), ("1.0", "0.5"), ("2.0", "1.0"), ("1.0", "2.0")
    ]  # fmt: skip


def test_fallback_variant_fills_a_row_and_says_so(fake_eval, tmp_path, monkeypatch) -> None:
    spec = tables.TABLES[3]  # scheduled sampling: give its w/o SS row a fallback variant
    row = dataclasses.replace(spec.rows[0], experiments=("sagnn_gt", "sagnn_no_ss"))
    patched = dataclasses.replace(spec, rows=(row, *spec.rows[1:]))
    monkeypatch.setitem(
        tables.TABLE_SETS, "simtown", (*tables.TABLES[:3], patched, *tables.TABLES[4:])
    )
    monkeypatch.setitem(tables.FALLBACK_NOTES, "sagnn_no_ss", "why it stands in")
    out = tmp_path / "t1"
    res = tables.make_tables(fake_eval.root, out, fake_eval.paper)
    assert res[3].rows[0].variant == "sagnn_no_ss"
    text = (out / "scheduled_sampling.md").read_text()
    assert "filled by `sagnn_no_ss` (why it stands in); `sagnn_gt` was not evaluated" in text
    fake_eval.add("sagnn_gt", 0)
    fake_eval.add("sagnn_gt", 1)
    res = tables.make_tables(fake_eval.root, out, fake_eval.paper)
    assert res[3].rows[0].variant == "sagnn_gt"
    assert "filled by" not in (out / "scheduled_sampling.md").read_text()


def test_cli_errors_name_the_file(fake_eval, tmp_path, capsys) -> None:
    missing = tmp_path / "nowhere.csv"
    args = ["--eval", str(fake_eval.root), "--out", str(tmp_path / "t")]
    assert tables_cli.main([*args, "--paper", str(missing)]) == 2
    assert str(missing) in capsys.readouterr().err
    bad = fake_eval.root / "fcn" / "seed1" / "metrics.json"
    bad.write_text(json.dumps({"schema": "other/9"}))
    assert tables_cli.main([*args, "--paper", str(fake_eval.paper)]) == 2
    assert f"{bad}: schema is 'other/9'" in capsys.readouterr().err
    bad.unlink()
    assert tables_cli.main([*args, "--paper", str(fake_eval.paper)]) == 2
    assert f"{bad} is missing" in capsys.readouterr().err
    assert not (tmp_path / "t").exists()


def test_an_undefined_value_is_said_not_dropped(fake_eval, tmp_path, capsys) -> None:
    tables.make_tables(fake_eval.root, tmp_path / "t", fake_eval.paper)
    err = capsys.readouterr().err
    bad = fake_eval.root / "drfnet" / "seed0" / "metrics.json"  # its motion_nll_final is null
    assert f"tables: {bad}: motion_nll_final undefined (NaN)" in err
    assert err.count("undefined (NaN)") == 1  # once per file, not once per table


def test_a_tree_that_mixes_runs_is_refused_naming_the_files(fake_eval, tmp_path, capsys) -> None:
    args = ["--eval", str(fake_eval.root), "--out", str(tmp_path / "t")]
    args += ["--paper", str(fake_eval.paper)]
    twin = fake_eval.root / "fcn" / "seed00"  # read as seed 0 as well
    shutil.copytree(fake_eval.root / "fcn" / "seed0", twin)
    assert tables_cli.main(args) == 2
    err = capsys.readouterr().err
    assert f"{fake_eval.root / 'fcn' / 'seed0'} and {twin} are both seed 0" in err
    shutil.rmtree(twin)
    other = fake_eval.root / "sagnn" / "seed1" / "metrics.json"
    m = json.loads(other.read_text())
    other.write_text(json.dumps({**m, "dt": 0.4}))  # another step length
    assert tables_cli.main(args) == 2
    err = capsys.readouterr().err
    assert "the evaluations disagree on dt: 0.5 in " in err and f"0.4 in {other}" in err
    other.write_text(json.dumps({**m, "experiment": "fcn"}))  # filed under the wrong row
    assert tables_cli.main(args) == 2
    assert f"{other}: evaluated as experiment 'fcn', filed under sagnn" in capsys.readouterr().err
    other.write_text(json.dumps({**m, "experiment": "sagnn"}))
    assert tables_cli.main(args) == 0
    empty = tmp_path / "empty"
    empty.mkdir()
    assert tables_cli.main(["--eval", str(empty), *args[2:]]) == 2
    assert f"{empty}: no evaluation in it" in capsys.readouterr().err


def test_cli_writes_tables(shared_eval, tmp_path, capsys) -> None:
    out = tmp_path / "t"
    argv = ["--eval", str(shared_eval.root), "--out", str(out), "--paper", str(shared_eval.paper)]
    metrics = tmp_path / "metrics" / "tables.json"
    assert tables_cli.main([*argv, "--metrics", str(metrics)]) == 0
    err = capsys.readouterr().err
    assert "main: 5 of 7 rows evaluated" in err and "extra is in no table" in err
    assert (out / "main.tex").is_file() and not (out / "metrics.json").exists()
    assert json.loads(metrics.read_text())["main/sagnn/n_seeds"] == 3


def test_default_paper_path() -> None:
    assert PAPER == tables.DEFAULT_PAPER and PAPER.is_file()
    assert PAPER.with_name(tables.DETECTION_PAPER_NAME).is_file()


def test_nuscenes_tables_carry_the_papers_nuscenes_numbers(fake_eval, tmp_path) -> None:
    out = tmp_path / "nus"
    res = tables.make_tables(fake_eval.root, out, tables.DEFAULT_PAPER, data="nuscenes")
    assert [r.spec.name for r in res] == ["main", "detection", "mechanism"]
    assert sorted(p.name for p in out.glob("*.md")) == ["detection.md", "main.md", "mechanism.md"]
    main = md_rows(out / "main.md")
    assert main["SA-GNN (Ours)"][main["header"].index("paper Avg. mAP")] == "19.74"
    assert main["STGAT"][main["header"].index("paper MCE")] == "55.80"
    det = md_rows(out / "detection.md")
    head = det["header"]
    cols = ["AP@0.5m", "AP@1m", "AP@2m", "AP@4m"]
    seeds = [
        json.loads((fake_eval.root / f"sagnn/seed{s}/metrics.json").read_text()) for s in (0, 1, 2)
    ]
    for col, key in zip(cols, ("det_ap_0.5", "det_ap_1", "det_ap_2", "det_ap_4"), strict=True):
        values = [100 * m[key] for m in seeds]  # sagnn's three seeds, in %
        mean, std = statistics.mean(values), statistics.stdev(values)
        assert det["SA-GNN (Ours)"][head.index(col)] == f"{mean:.2f} ± {std:.2f}"
    paper = [det["SA-GNN (Ours)"][head.index(f"paper {c}")] for c in cols]
    assert paper == ["72.10", "72.70", "73.10", "73.90"]  # the paper's backbone without map
    assert det["MultiPath"][head.index("paper AP@1m")] == "—"  # the paper has no such row
    assert "Paper (nuScenes detection)" in (out / "detection.tex").read_text()


def test_unknown_data_is_refused(fake_eval, tmp_path, capsys) -> None:
    args = ["--eval", str(fake_eval.root), "--out", str(tmp_path / "o"), "--data", "atg4d"]
    with pytest.raises(SystemExit) as exc:
        tables_cli.main([*args, "--paper", str(fake_eval.paper)])
    assert exc.value.code == 2 and "invalid choice: 'atg4d'" in capsys.readouterr().err
    with pytest.raises(tables.ReportError, match="unknown data 'ucy'; allowed: simtown, nuscenes"):
        tables.make_tables(fake_eval.root, tmp_path / "o", fake_eval.paper, data="ucy")


def test_mechanism_table_compares_scene_and_p_agg_within_each_row(built, shared_eval) -> None:
    """Scene Avg. mAP minus P_agg Avg. mAP per row, paired over that row's seeds (scipy)."""
    out, _ = built
    files = [shared_eval.root / "sagnn" / f"seed{s}" / "metrics.json" for s in (0, 1, 2)]
    evals = [json.loads(f.read_text()) for f in files]
    scene, agg = [m["scene_avg_map"] for m in evals], [m["agg_avg_map"] for m in evals]
    want = stats.ttest_rel(scene, agg)
    flat = json.loads((out / "metrics.json").read_text())
    key = "mechanism/sagnn/scene_avg_map-agg_avg_map"
    assert flat[f"{key}_p"] == pytest.approx(want.pvalue, rel=1e-12)
    assert flat[f"{key}_delta"] == pytest.approx(
        100 * statistics.mean(scene) - 100 * statistics.mean(agg)
    )
    md = (out / "mechanism.md").read_text()
    assert "scene Avg. mAP − P_agg Avg. mAP" in md and "paper " not in md.split("\n\n")[1]
    tex = (out / "mechanism.tex").read_text()
    assert "Paper (" not in tex
    with (out / "mechanism.csv").open() as f:
        rows = {r["variant"]: r for r in csv.DictReader(f)}
    assert float(rows["sagnn"][f"{key.split('/')[-1]}_p"]) == pytest.approx(want.pvalue)


def test_constant_velocity_row_reads_the_reference_on_ours_pairs(built) -> None:
    out, _ = built

    cv_label = "Const. velocity (oracle), SA-GNN's pairs"
    for name in ("main", "ablation", "scheduled_sampling"):
        rows = md_rows(out / f"{name}.md")
        assert rows[cv_label][1] == "sagnn", name  # filled from SA-GNN's evaluations
    main = md_rows(out / "main.md")
    nll, avg = main["header"].index("NLL"), main["header"].index("Avg. mAP")
    seeds = [metrics_for("sagnn", s)["reference_cv_nll_final"] for s in (0, 1, 2)]
    assert main[cv_label][nll] == f"{statistics.mean(seeds):.2f} ± {statistics.stdev(seeds):.2f}"
    assert main[cv_label][avg] == "—"  # no scene output of its own
    # tested against SA-GNN's own motion, paired over the same seeds
    flat = json.loads((out / "metrics.json").read_text())
    ours = [metrics_for("sagnn", s)["motion_nll_final"] for s in (0, 1, 2)]
    want = stats.ttest_rel(seeds, ours).pvalue
    assert flat["main/sagnn_reference_cv/motion_nll_final_p"] == pytest.approx(want, rel=1e-12)
    assert flat["main/sagnn_reference_cv/motion_nll_final_mean"] == pytest.approx(
        statistics.mean(seeds)
    )
    assert "main/sagnn_reference_cv/scene_avg_map_mean" not in flat
    assert flat["main/sagnn/motion_nll_final_mean"] == pytest.approx(statistics.mean(ours))
    # nuScenes has no velocities: no such row there
    assert all(r.motion_from is None for s in TABLE_SETS["nuscenes"] for r in s.rows)


def _add_bootstrap(folder: Path, avg_map: np.ndarray, scenes=("a", "b", "c"), seed=0) -> None:
    write_bootstrap(
        folder / "bootstrap.npz", ["scene_avg_map"], avg_map[:, None], list(scenes), seed
    )


def test_cells_carry_the_bootstrap_interval_of_the_seed_mean(fake_eval, tmp_path) -> None:
    rng = np.random.default_rng(0)
    reps = {s: 0.30 + 0.02 * s + 0.01 * rng.standard_normal(400) for s in range(3)}
    for s, r in reps.items():
        _add_bootstrap(fake_eval.root / "sagnn" / f"seed{s}", r)
    _add_bootstrap(fake_eval.root / "fcn" / "seed0", reps[0])  # fcn seeds 1, 2 have none
    out = tmp_path / "t"
    tables.make_tables(fake_eval.root, out, fake_eval.paper)
    rows = md_rows(out / "ablation.md")
    col = rows["header"].index("Avg. mAP")
    mean = np.mean([reps[s] for s in range(3)], axis=0)  # draw by draw over the seeds
    lo, hi = np.percentile(mean, [2.5, 97.5]) * 100
    assert rows["SA-GNN (Ours)"][col] == f"32.00 ± 2.00 [{lo:.2f}, {hi:.2f}]"
    assert rows["FCN"][col] == "27.00 ± 2.65"  # not every seed has draws: no interval
    final = rows["header"].index("Final mAP")
    assert "[" not in rows["SA-GNN (Ours)"][final]  # a key the draws do not hold
    text = (out / "ablation.md").read_text()
    assert "95 % percentile bootstrap interval of the seed mean over the test scenes (400" in text
    line = next(r for r in csv.DictReader((out / "ablation.csv").open()) if r["variant"] == "sagnn")
    assert float(line["scene_avg_map_ci_low"]) == pytest.approx(lo)
    assert float(line["scene_avg_map_ci_high"]) == pytest.approx(hi)
    assert line["scene_final_map_ci_low"] == ""


def test_bootstraps_of_other_draws_are_refused(fake_eval, tmp_path, capsys) -> None:
    r = np.linspace(0.2, 0.4, 50)
    _add_bootstrap(fake_eval.root / "sagnn" / "seed0", r)
    _add_bootstrap(fake_eval.root / "sagnn" / "seed1", r, scenes=("a", "b", "d"))
    args = ["--eval", str(fake_eval.root), "--out", str(tmp_path / "t")]
    assert tables_cli.main([*args, "--paper", str(fake_eval.paper)]) == 2
    assert "differ in their test scenes; rerun evaluate" in capsys.readouterr().err
    _add_bootstrap(fake_eval.root / "sagnn" / "seed1", r, seed=1)
    assert tables_cli.main([*args, "--paper", str(fake_eval.paper)]) == 2
    assert "differ in their draw seed" in capsys.readouterr().err


def test_within_row_differences_get_their_own_interval(fake_eval, tmp_path) -> None:
    """The mechanism table's scene − P_agg interval is taken draw by draw (paired draws), not
    from the two columns' intervals."""
    rng = np.random.default_rng(1)
    diffs = []
    for s in range(3):
        agg = 0.2 + 0.03 * rng.standard_normal(300)
        scene = agg + 0.01 + 0.002 * rng.standard_normal(300)  # tightly paired with agg
        keys = ["scene_avg_map", "agg_avg_map"]
        folder = fake_eval.root / "sagnn" / f"seed{s}"
        write_bootstrap(folder / "bootstrap.npz", keys, np.stack([scene, agg], 1), ["a"], 0)
        diffs.append(scene - agg)
    out = tmp_path / "t"
    tables.make_tables(fake_eval.root, out, fake_eval.paper)
    lo, hi = np.percentile(np.mean(diffs, axis=0), [2.5, 97.5]) * 100
    flat = json.loads((out / "metrics.json").read_text())
    key = "mechanism/sagnn/scene_avg_map-agg_avg_map"
    assert (flat[f"{key}_ci_low"], flat[f"{key}_ci_high"]) == pytest.approx((lo, hi))
    assert hi - lo < 0.5  # far narrower than either column's own interval (about 3.4 points)
    assert f"[{lo:.2f}, {hi:.2f}]" in (out / "mechanism.md").read_text()
