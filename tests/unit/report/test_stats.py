"""Seed summaries and the significance test against scipy computed here."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats as sps

from pedpnp.report import stats as stats_mod
from pedpnp.report.stats import compare, summarize


def test_summary_format() -> None:
    s = summarize({0: 0.30, 1: 0.32, 2: 0.34})
    assert (s.mean, s.n) == (pytest.approx(0.32), 3)
    assert s.std == pytest.approx(np.std([0.30, 0.32, 0.34], ddof=1))
    assert s.format(100) == "32.00 ± 2.00"
    assert summarize({5: 4.0}).format() == "4.00"  # one seed: no ±
    assert summarize({0: math.nan, 1: 1.0, 2: 2.0}).format() == "1.50 ± 0.71 (n=2)"
    assert summarize({0: math.nan}).format() == "n/a"  # evaluated, undefined
    assert summarize({}).format() == "—"  # not evaluated


def test_paired_t_matches_scipy() -> None:
    row, ref = {0: 1.0, 1: 2.5, 2: 2.0, 7: 9.0}, {0: 0.5, 1: 1.0, 2: 1.9, 3: 4.0}
    c = compare(row, ref)  # seeds 0, 1, 2 are common; 7 and 3 are unpaired and left out
    expect = sps.ttest_rel([1.0, 2.5, 2.0], [0.5, 1.0, 1.9])
    assert (c.method, c.n) == ("paired t", 3)
    assert c.p == pytest.approx(expect.pvalue, rel=1e-12)
    assert c.statistic == pytest.approx(expect.statistic, rel=1e-12)
    assert c.delta == pytest.approx(np.mean([0.5, 1.5, 0.1]))
    assert expect.pvalue > 0.05 and not c.significant
    assert c.format() == f"Δ +0.70, p={expect.pvalue:.3g} (n.s.)"


def test_welch_when_no_seed_is_shared() -> None:
    c = compare({3: 1.0, 4: 1.2, 5: 1.1}, {0: 2.0, 1: 2.4})
    expect = sps.ttest_ind([1.0, 1.2, 1.1], [2.0, 2.4], equal_var=False)
    assert c.method == "Welch t"
    assert c.p == pytest.approx(expect.pvalue, rel=1e-12)
    assert c.delta == pytest.approx(1.1 - 2.2)


def test_no_test_without_replication() -> None:
    one = compare({0: 1.0}, {0: 2.0, 1: 3.0})
    assert one.method == "n/a: one seed" and math.isnan(one.p) and one.delta == -1.5
    assert not one.significant and one.format() == "Δ -1.50, n/a: one seed"
    flat = compare({0: 1.0, 1: 2.0}, {0: 0.5, 1: 1.5})  # the same difference at every seed
    assert flat.method.startswith("n/a: no seed-to-seed") and math.isnan(flat.p)
    assert compare({}, {0: 1.0}).format() == "n/a: no results"


def test_holm_by_hand_and_nan_is_no_test() -> None:
    from pedpnp.report.stats import holm

    # sorted: 0.005*4 = 0.02, 0.01*3 = 0.03, 0.03*2 = 0.06, 0.04*1 = 0.04 -> running max 0.06
    assert holm([0.01, 0.04, 0.03, 0.005]) == pytest.approx([0.03, 0.06, 0.06, 0.02])
    out = holm([0.01, math.nan, 0.04])  # a family of 2
    assert out[0] == pytest.approx(0.02) and math.isnan(out[1]) and out[2] == pytest.approx(0.04)
    assert holm([0.6, 0.7]) == [1.0, 1.0]  # capped
    assert holm([]) == []


def test_a_comparison_is_judged_by_its_adjusted_p() -> None:
    import dataclasses

    from pedpnp.report.stats import Comparison

    c = Comparison("paired t", 3, 0.1, 5.0, 0.01)
    assert c.significant and c.format() == "Δ +0.10, p=0.01"
    adjusted = dataclasses.replace(c, p_holm=0.08)
    assert not adjusted.significant and adjusted.format() == "Δ +0.10, p=0.01, Holm 0.08 (n.s.)"


def test_bootstrap_interval_averages_seeds_draw_by_draw() -> None:
    a, b = np.arange(100.0), np.arange(100.0)[::-1].copy()  # means are all 49.5
    ci = stats_mod.bootstrap_interval({0: a, 1: b})
    assert (ci.low, ci.high, ci.draws) == (49.5, 49.5, 100)
    alone = stats_mod.bootstrap_interval({0: a})
    assert (alone.low, alone.high) == pytest.approx(tuple(np.percentile(a, [2.5, 97.5])))
    a[:3] = np.nan  # undefined on 3 draws: those draws go, the rest stay
    assert stats_mod.bootstrap_interval({0: a, 1: b}).draws == 97
    a[:10] = np.nan  # 10 % undefined: below the 95 % needed, no interval
    assert stats_mod.bootstrap_interval({0: a, 1: b}).format() == ""
    assert stats_mod.bootstrap_interval({}).draws == 0


def test_paired_difference_matches_scipy_and_its_t_interval() -> None:
    from scipy import stats as sps

    from pedpnp.report.stats import paired_difference

    x, y = [1.0, 2.5, 3.0, 4.2], [0.5, 2.0, 3.3, 3.0]
    r = paired_difference(x, y)
    d = np.array(x) - np.array(y)
    assert r["n"] == 4 and r["mean"] == pytest.approx(d.mean())
    assert r["p"] == pytest.approx(sps.ttest_rel(x, y).pvalue)
    lo, hi = sps.t.interval(0.95, 3, loc=d.mean(), scale=sps.sem(d))
    assert (r["lo"], r["hi"]) == pytest.approx((lo, hi))
    assert math.isnan(paired_difference([1.0], [0.0])["p"])


def test_mdd80_is_the_effect_a_simulated_paired_t_test_detects_80_percent_of_the_time() -> None:
    from scipy import stats as sps

    from pedpnp.report.stats import mdd80

    n, sd = 5, 1.0
    delta = mdd80(sd, n)
    rng = np.random.default_rng(0)
    d = rng.normal(delta, sd, size=(40000, n))
    t = d.mean(1) / (d.std(1, ddof=1) / math.sqrt(n))
    power = float((np.abs(t) > sps.t.ppf(0.975, n - 1)).mean())
    assert power == pytest.approx(0.8, abs=0.01)
    assert math.isnan(mdd80(1.0, 1)) and math.isnan(mdd80(0.0, 5))


def test_paired_table_holds_one_line_per_comparison_with_holm_over_all() -> None:
    from pedpnp.report.stats import holm, paired_difference, paired_table

    rows = [
        ("a", "g1", [1.0, 2.0, 3.5], [0.5, 1.0, 3.0]),
        ("b", "g2", [1.0, 1.1, 1.3], [1.0, 1.0, 1.0]),
    ]
    lines = paired_table(rows, ("what", "group", "x", "y"))
    assert lines[0].startswith("| what | group | n | x: mean ± sd | y: mean ± sd | Δ x − y")
    assert len(lines) == 4
    p = [paired_difference(x, y)["p"] for *_, x, y in rows]
    for line, h in zip(lines[2:], holm(p), strict=True):
        assert f"| {h:.3g} |" in line
