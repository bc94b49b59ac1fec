"""Seed statistics: mean ± sample std over seeds, and a seed-level test of a row against the
table's reference row.

The test (:func:`compare`): a two-sided paired t-test (``scipy.stats.ttest_rel``) over the seeds
both rows were evaluated with, when there are at least two (and the differences vary: a constant
difference has no t statistic); otherwise Welch's t-test
(``scipy.stats.ttest_ind(equal_var=False)``) when each row has at least two seeds; otherwise none
("n/a: one seed"). Seeds are the unit of replication: each is a full training run, so the test
asks whether the difference is larger than seed-to-seed variation, not whether it is larger than
test-set noise. With 2-3 seeds it has little power; "not significant" then means "not shown".

Test-scene sampling is the other source of noise: :func:`bootstrap_interval` gives the 95 %
percentile interval of a cell's seed mean over resamples of the test scenes
(:mod:`pedpnp.metrics.bootstrap`; the same draws for every seed, so the seeds' replicates
average draw by draw). It says how much the number would move on another test set of the same
size, for these trained networks.

A table runs many such tests; :func:`holm` adjusts the p-values of one family (Holm's step-down
method, which controls the family-wise error rate at ``ALPHA`` under any dependence), and a
:class:`Comparison` is significant by its adjusted p once one is set.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import optimize, stats

ALPHA = 0.05


@dataclass(frozen=True)
class Summary:
    """Mean and sample standard deviation (ddof=1; NaN when n < 2) of the finite values."""

    mean: float
    std: float
    n: int
    n_total: int

    def format(self, scale: float = 1.0, digits: int = 2) -> str:
        """``"m ± s"``; ``"m"`` with one seed; ``" (n=k)"`` when seeds were NaN; ``"n/a"`` when
        every seed was NaN; ``"—"`` without seeds."""
        if self.n == 0:
            return "n/a" if self.n_total else "—"
        text = f"{self.mean * scale:.{digits}f}"
        if self.n > 1:
            text += f" ± {self.std * scale:.{digits}f}"
        if self.n < self.n_total:
            text += f" (n={self.n})"
        return text


def summarize(values: dict[int, float]) -> Summary:
    """Summary of ``{seed: value}`` over its finite values."""
    finite = np.array([v for v in values.values() if math.isfinite(v)], dtype=float)
    n = finite.size
    mean = float(finite.mean()) if n else math.nan
    std = float(finite.std(ddof=1)) if n > 1 else math.nan
    return Summary(mean, std, n, len(values))


@dataclass(frozen=True)
class Comparison:
    """``row - reference``: the method used, the seeds it used, the mean difference, t and p."""

    method: str
    n: int
    delta: float
    statistic: float
    p: float
    #: the Holm-adjusted p within its family (:func:`holm`); NaN: not adjusted
    p_holm: float = math.nan

    @property
    def p_used(self) -> float:
        """The p the verdict uses: the Holm-adjusted one when set, else the raw one."""
        return self.p_holm if math.isfinite(self.p_holm) else self.p

    @property
    def significant(self) -> bool:
        """``p_used < ALPHA`` (False when no test was possible)."""
        return math.isfinite(self.p_used) and self.p_used < ALPHA

    def format(self, scale: float = 1.0, digits: int = 2) -> str:
        """``"Δ +1.23, p=0.012, Holm 0.048"``, or the reason there is no p-value."""
        if not math.isfinite(self.delta):
            return self.method
        text = f"Δ {self.delta * scale:+.{digits}f}"
        if not math.isfinite(self.p):
            return f"{text}, {self.method}"
        text += f", p={self.p:.3g}"
        if math.isfinite(self.p_holm):
            text += f", Holm {self.p_holm:.3g}"
        return text + ("" if self.significant else " (n.s.)")


@dataclass(frozen=True)
class Interval:
    """A bootstrap interval of a cell's seed mean; ``draws``: the resamples it used."""

    low: float
    high: float
    draws: int

    def format(self, scale: float = 1.0, digits: int = 2) -> str:
        """``"[lo, hi]"``, or ``""`` when undefined."""
        if not (math.isfinite(self.low) and math.isfinite(self.high)):
            return ""
        return f"[{self.low * scale:.{digits}f}, {self.high * scale:.{digits}f}]"


NO_INTERVAL = Interval(math.nan, math.nan, 0)


def bootstrap_interval(
    replicates: dict[int, np.ndarray], level: float = 0.95, min_share: float = 0.95
) -> Interval:
    """The percentile interval at ``level`` of the mean over seeds, from ``{seed: (B,)}``
    replicates drawn with the same scene resamples: draw ``b`` of the mean is the mean of the
    seeds' draw ``b``. A draw where some seed is NaN (the metric undefined on that resample) is
    left out; with fewer than ``min_share`` of the draws left, or no seeds, there is none."""
    if not replicates:
        return NO_INTERVAL
    stacked = np.stack([np.asarray(v, dtype=float) for _, v in sorted(replicates.items())])
    ok = np.isfinite(stacked).all(0)
    if ok.sum() < min_share * stacked.shape[1] or not ok.any():
        return NO_INTERVAL
    means = stacked[:, ok].mean(0)
    tail = 100.0 * (1.0 - level) / 2.0
    low, high = np.percentile(means, [tail, 100.0 - tail])
    return Interval(float(low), float(high), int(ok.sum()))


def holm(p: list[float]) -> list[float]:
    """Holm's step-down adjustment of the family ``p`` (NaN entries are no test: they stay NaN and
    do not count in the family's size): with the ``m`` finite values sorted ascending,
    ``p_(i) * (m - i + 1)`` made non-decreasing by a running maximum and capped at 1, returned in
    the input order."""
    finite = [i for i, v in enumerate(p) if math.isfinite(v)]
    m = len(finite)
    out = [math.nan] * len(p)
    running = 0.0
    for rank, i in enumerate(sorted(finite, key=lambda i: p[i])):
        running = max(running, min(1.0, p[i] * (m - rank)))
        out[i] = running
    return out


def compare(row: dict[int, float], reference: dict[int, float]) -> Comparison:
    """Test ``row`` against ``reference`` (both ``{seed: value}``); see the module docstring."""
    a = {s: v for s, v in row.items() if math.isfinite(v)}
    b = {s: v for s, v in reference.items() if math.isfinite(v)}
    common = sorted(set(a) & set(b))
    if len(common) >= 2:
        x, y = np.array([a[s] for s in common]), np.array([b[s] for s in common])
        delta = float((x - y).mean())
        if np.ptp(x - y) <= 1e-12 * max(1.0, np.abs(x).max(), np.abs(y).max()):
            return Comparison("n/a: no seed-to-seed variation", len(common), delta, *[math.nan] * 2)
        res = stats.ttest_rel(x, y)
        method = "paired t"
        return Comparison(method, len(common), delta, float(res.statistic), float(res.pvalue))
    if not a or not b:
        return Comparison("n/a: no results", 0, math.nan, math.nan, math.nan)
    delta = float(np.mean(list(a.values())) - np.mean(list(b.values())))
    if len(a) >= 2 and len(b) >= 2:
        res = stats.ttest_ind(list(a.values()), list(b.values()), equal_var=False)
        return Comparison(
            "Welch t", len(a) + len(b), delta, float(res.statistic), float(res.pvalue)
        )
    return Comparison("n/a: one seed", len(a) + len(b), delta, math.nan, math.nan)


def mdd80(sd: float, n: int) -> float:
    """The paired mean difference a two-sided paired t-test (α = 0.05) of ``n`` pairs with paired
    sd ``sd`` detects with 80 % power (noncentral t); NaN when ``n < 2`` or ``sd`` is not > 0."""
    if n < 2 or not sd > 0:
        return math.nan
    df, crit = n - 1, stats.t.ppf(0.975, n - 1)

    def power(delta: float) -> float:
        nc = delta / (sd / math.sqrt(n))
        lower = stats.nct.cdf(-crit, df, nc)  # the far tail: < 1e-3 here, NaN in scipy at times
        return stats.nct.sf(crit, df, nc) + (0.0 if math.isnan(lower) else lower) - 0.8

    se = sd / math.sqrt(n)
    return float(optimize.brentq(power, 1e-9 * se, 30 * se))  # nc from ~0 to 30


def paired_difference(x: list[float], y: list[float]) -> dict[str, float]:
    """``x - y`` paired: ``n``, ``mean``, its 95 % t interval ``lo``/``hi``, the paired t-test's
    two-sided ``p`` (NaN below two pairs or without variation) and :func:`mdd80`."""
    d = np.array(x, dtype=float) - np.array(y, dtype=float)
    n = d.size
    sd = float(d.std(ddof=1)) if n > 1 else math.nan
    half = stats.t.ppf(0.975, n - 1) * sd / math.sqrt(n) if n > 1 else math.nan
    p = float(stats.ttest_rel(x, y).pvalue) if n > 1 and sd > 0 else math.nan
    return {"n": n, "mean": float(d.mean()), "lo": d.mean() - half, "hi": d.mean() + half,
            "p": p, "mdd80": mdd80(sd, n)}  # fmt: skip


def paired_table(
    rows: list[tuple[str, str, list[float], list[float]]], names: tuple[str, str, str, str]
) -> list[str]:
    """A Markdown table of paired comparisons: one line per ``(label, group, x, y)`` with n, the
    two means ± sd, ``x - y`` with its 95 % t interval (:func:`paired_difference`), p, Holm's p
    over every row (:func:`holm`) and ``mdd80``. ``names``: the label and group column titles
    and what ``x`` and ``y`` are called."""
    label, group, xn, yn = names
    tests = [paired_difference(x, y) for _, _, x, y in rows]
    adjusted = holm([t["p"] for t in tests])
    lines = [
        f"| {label} | {group} | n | {xn}: mean ± sd | {yn}: mean ± sd | Δ {xn} − {yn} [95 % CI] "
        "| p | Holm p | mdd80 |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for (lab, grp, x, y), t, h in zip(rows, tests, adjusted, strict=True):
        lines.append(
            f"| {lab} | {grp} | {t['n']} | {np.mean(x):.2f} ± {np.std(x, ddof=1):.2f} | "
            f"{np.mean(y):.2f} ± {np.std(y, ddof=1):.2f} | {t['mean']:+.2f} "
            f"[{t['lo']:+.2f}, {t['hi']:+.2f}] | {t['p']:.3g} | {h:.3g} | {t['mdd80']:.2f} |"
        )
    return lines
