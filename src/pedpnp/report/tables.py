"""``python -m pedpnp.cli.tables --eval eval --out tables [--data simtown|nuscenes] [--paper CSV]
[--metrics JSON]``.

Reads ``eval/<variant>/seed<k>/metrics.json`` and writes, for each table of the ``--data`` set
(:data:`pedpnp.report.spec.TABLE_SETS`; ``simtown``: ``main``, ``ablation``, ``lambdas``,
``scheduled_sampling`` against the paper's ATG4D numbers; ``nuscenes``: ``main`` and ``detection``
against its nuScenes numbers; both: ``mechanism``, the scene output against P_agg, which has no
paper counterpart), ``<out>/<name>.md``, ``<name>.tex`` and ``<name>.csv``, and a flat
metrics file for ``dvc metrics show`` (``--metrics PATH``, default ``<out>/metrics.json``; outside
``<out>`` when ``<out>`` is itself a DVC output).

Each table has the paper's rows in the paper's order. A cell is the mean ± sample std (ddof=1)
over the seeds found (one seed: the mean alone; the ``n`` column says how many), followed by
``[lo, hi]``, the 95 % bootstrap interval of that mean over the test scenes, when every seed
folder of the cell holds a ``bootstrap.npz`` (``pedpnp.evaluate``), in the paper's
units: APs in percent, ACE / MCE in percent, NLL in nats, RMSE in metres. Beside our columns is
the paper's block from ``paper_tables.csv`` (ATG4D for SimTown, a different dataset than ours:
compare trends, not values; nuScenes rows for nuScenes) or, for the nuScenes detection table,
``paper_detection_nuscenes.csv`` beside it. A row whose variant was not evaluated shows "—" and
is listed in a footnote. Every row is tested against the table's reference row
(:mod:`pedpnp.report.stats`) and the differences and p-values form a second table below the first;
a table with ``pairs`` also compares two of its columns within each row (``mechanism``: scene
output minus P_agg), paired over the row's seeds (``<a>-<b>_delta`` / ``_p`` in the CSV and the
flat metrics).

``metrics.json`` is flat: ``<table>/<variant>/<key>_mean``, ``_std``, ``_n``, ``_ci_low``, ``_ci_high``, ``_delta``, ``_p``, ``_p_holm``
and ``<table>/<variant>/n_seeds`` (``<variant>_reference_cv`` for the constant-velocity row), in
the tables' units (AP in percent); undefined values (std of
one seed, p without a test) are left out. The CSV has the same numbers, one row per paper row.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pedpnp.core.io import atomic_write_text
from pedpnp.core.paths import paper_tables
from pedpnp.report.evaldir import (
    ReportError,
    check_tree,
    discover,
    load_bootstraps,
    load_metrics,
    metric,
    progress,
)
from pedpnp.report.spec import FALLBACK_NOTES, TABLE_SETS, TABLES, Column, Row, TableSpec
from pedpnp.report.stats import (
    ALPHA,
    NO_INTERVAL,
    Comparison,
    Interval,
    Summary,
    bootstrap_interval,
    compare,
    holm,
    summarize,
)

#: The paper's reference numbers, packaged (``pedpnp/resources/paper/``, README there).
DEFAULT_PAPER = paper_tables()
#: The paper's nuScenes detection table; by default looked for beside ``--paper``.
DETECTION_PAPER_NAME = "paper_detection_nuscenes.csv"
LAMBDA_COLUMNS = ("lambda1", "lambda2", "lambda3", "lambda4")


@dataclass
class RowResult:
    """One row's numbers: the variant that filled it (None: not evaluated), per column the
    ``{seed: value}`` found, their summary, the paper's value and the test against the reference
    row (None for the reference itself)."""

    row: Row
    variant: str | None
    values: dict[str, dict[int, float]]
    summaries: dict[str, Summary]
    paper: dict[str, float]
    tests: dict[str, Comparison] | None = None
    #: ``{"<a>-<b>": column a against column b of this row, over its seeds}`` (``spec.pairs``)
    pair_tests: dict[str, Comparison] = field(default_factory=dict)
    #: per column, the 95 % bootstrap interval over test scenes of the seed mean (every seed of
    #: the cell needs a ``bootstrap.npz`` holding the key, else none)
    intervals: dict[str, Interval] = field(default_factory=dict)
    #: per ``spec.pairs`` key, the same interval of the within-row difference (column a − b)
    pair_intervals: dict[str, Interval] = field(default_factory=dict)

    @property
    def name(self) -> str | None:
        """The row's id in the flat metrics: its variant, ``<variant>_<motion_from>`` for a
        reference row (None: not evaluated)."""
        if self.variant is None or self.row.motion_from is None:
            return self.variant
        return f"{self.variant}_{self.row.motion_from}"

    @property
    def n_seeds(self) -> int:
        """Seeds evaluated for this row's variant."""
        return max((len(v) for v in self.values.values()), default=0)


@dataclass
class TableResult:
    """A built table: its spec and one :class:`RowResult` per paper row."""

    spec: TableSpec
    rows: list[RowResult]

    @property
    def reference(self) -> RowResult:
        """The row the others are tested against."""
        return self.rows[self.spec.reference]


def load_paper(
    path: Path, specs: Sequence[TableSpec] = TABLES, paper_file: str = "tables"
) -> list[dict[str, str]]:
    """The rows of ``paper_tables.csv`` (``paper_file="tables"``) or of the nuScenes detection
    CSV, holding the paper columns of those ``specs`` that read it; a missing file or column is an
    error naming it."""
    if not path.is_file():
        flag = "--paper" if paper_file == "tables" else "--paper-detection"
        raise ReportError(f"paper tables {path} do not exist (pass {flag} PATH)")
    with path.open(newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    need = {"table", "dataset", "model", *LAMBDA_COLUMNS} if paper_file == "tables" else {"model"}
    need |= {
        c.paper for spec in specs if spec.paper_file == paper_file for c in spec.columns if c.paper
    }
    missing = need - set(rows[0] if rows else ())
    if missing:
        raise ReportError(f"{path}: missing columns {sorted(missing)}")
    return rows


def _float(text: str) -> float:
    return float(text) if text.strip() else math.nan


def _is_paper_row(r: dict[str, str], spec: TableSpec, row: Row) -> bool:
    """Whether CSV row ``r`` is ``row`` of ``spec``: by model alone in the detection CSV; by
    table, dataset, model and λ in ``paper_tables.csv``."""
    if r["model"] != row.paper_model:
        return False
    if spec.paper_file != "tables":
        return True
    same_lambdas = row.lambdas is None or tuple(_float(r[c]) for c in LAMBDA_COLUMNS) == tuple(
        map(float, row.lambdas)
    )
    return r["table"] == spec.name and r["dataset"] == spec.dataset and same_lambdas


def paper_values(paper: list[dict[str, str]], spec: TableSpec, row: Row, path: Path) -> dict:
    """``{column key: paper value}`` (NaN where the paper has none) for ``row`` of ``spec``;
    ``paper`` holds the rows of the spec's ``paper_file``."""
    if row.paper_model is None:
        return {c.key: math.nan for c in spec.columns}
    hits = [r for r in paper if _is_paper_row(r, spec, row)]
    if len(hits) != 1:
        what = (
            f"{spec.dataset} row for table {spec.name!r}" if spec.paper_file == "tables" else "row"
        )
        raise ReportError(
            f"{path}: expected one {what}, model "
            f"{row.paper_model!r}{f', λ={row.lambdas}' if row.lambdas else ''}; found {len(hits)}"
        )
    return {c.key: _float(hits[0][c.paper]) if c.paper else math.nan for c in spec.columns}


def _interval(
    seeds: dict[int, Path], key: str | None, boots: dict[Path, dict[str, Any]], values: dict
) -> Interval:
    """The cell's bootstrap interval: over the seeds with a finite value, each needing ``key``
    in its ``bootstrap.npz``; none when one lacks it."""
    used = {s: d for s, d in seeds.items() if math.isfinite(values.get(s, math.nan))}
    if key is None or not used or any(key not in boots.get(d, {}) for d in used.values()):
        return NO_INTERVAL
    return bootstrap_interval({s: boots[d][key] for s, d in used.items()})


def _pair_interval(
    seeds: dict[int, Path],
    keys: tuple[str | None, str | None],
    boots: dict[Path, dict[str, Any]],
    values: tuple[dict, dict],
) -> Interval:
    """The bootstrap interval of the seed mean of column a − column b, draw by draw, over the
    seeds where both are finite (each needing both keys in its ``bootstrap.npz``)."""
    ka, kb = keys
    used = {
        s: d
        for s, d in seeds.items()
        if math.isfinite(values[0].get(s, math.nan)) and math.isfinite(values[1].get(s, math.nan))
    }
    if ka is None or kb is None or not used:
        return NO_INTERVAL
    if any(ka not in boots.get(d, {}) or kb not in boots.get(d, {}) for d in used.values()):
        return NO_INTERVAL
    return bootstrap_interval({s: boots[d][ka] - boots[d][kb] for s, d in used.items()})


def build_table(
    spec: TableSpec,
    found: dict[str, dict[int, Path]],
    metrics: dict[Path, dict[str, Any]],
    paper: list[dict[str, str]],
    paper_path: Path,
    boots: dict[Path, dict[str, Any]] | None = None,
) -> TableResult:
    """Fill ``spec`` from the evaluations ``found`` (:func:`~pedpnp.report.evaldir.discover`),
    whose ``metrics.json`` contents are ``metrics[seed folder]`` (and bootstrap replicates
    ``boots[seed folder]``, :func:`~pedpnp.report.evaldir.load_bootstraps`), and test each row
    against the reference row, column by column."""
    boots = boots or {}
    rows = []
    for row in spec.rows:
        variant = next((v for v in row.experiments if v in found), None)
        seeds = found.get(variant, {}) if variant else {}
        keys = {c.key: row.key(c) for c in spec.columns}
        values = {
            col: {s: metric(metrics[d], key, d / "metrics.json") for s, d in seeds.items()}
            if key
            else {}
            for col, key in keys.items()
        }
        summaries = {k: summarize(v) for k, v in values.items()}
        intervals = {c: _interval(seeds, keys[c], boots, values[c]) for c in keys}
        pair_intervals = {
            _pair_key(a, b): _pair_interval(
                seeds, (keys[a.key], keys[b.key]), boots, (values[a.key], values[b.key])
            )
            for a, b in spec.pairs
        }
        paper_row = paper_values(paper, spec, row, paper_path)
        rows.append(
            RowResult(
                row,
                variant,
                values,
                summaries,
                paper_row,
                intervals=intervals,
                pair_intervals=pair_intervals,
            )
        )
    ref = rows[spec.reference]
    for i, r in enumerate(rows):
        if i != spec.reference:
            r.tests = {k: compare(v, ref.values[k]) for k, v in r.values.items()}
        if r.variant is not None and r.row.motion_from is None:
            r.pair_tests = {
                _pair_key(a, b): compare(r.values[a.key], r.values[b.key]) for a, b in spec.pairs
            }
    _adjust(rows, "tests")
    _adjust(rows, "pair_tests")
    return TableResult(spec, rows)


def _say_undefined(metrics: dict[Path, dict[str, Any]], keys: list[str]) -> None:
    """One progress line per evaluation file naming the table columns it holds as NaN / null:
    those seeds are left out of their cells (which then say ``(n=k)``), never silently."""
    for d, m in sorted(metrics.items()):
        bad = sorted({k for k in keys if k in m and not math.isfinite(float(m[k]))})
        if bad:
            progress(
                f"tables: {d / 'metrics.json'}: {', '.join(bad)} undefined (NaN); this seed is "
                "left out of those cells"
            )


def _adjust(rows: list[RowResult], attr: str) -> None:
    """Holm-adjust (:func:`~pedpnp.report.stats.holm`) one family in place: every test of
    ``attr`` (``tests``: each row against the reference, every column; ``pair_tests``: the
    within-row pairs) of the table's rows."""
    where = [(r, k) for r in rows for k in (getattr(r, attr) or {})]
    adjusted = holm([getattr(r, attr)[k].p for r, k in where])
    for (r, k), p in zip(where, adjusted, strict=True):
        getattr(r, attr)[k] = dataclasses.replace(getattr(r, attr)[k], p_holm=p)


def _pair_key(a: Column, b: Column) -> str:
    return f"{a.key}-{b.key}"


# ---------------------------------------------------------------------------------- rendering


def _num(x: float, scale: float = 1.0) -> str:
    return "—" if not math.isfinite(x) else f"{x * scale:.2f}"


def _key_cells(r: RowResult) -> list[str]:
    return [f"{x:g}" for x in r.row.lambdas] if r.row.lambdas else [r.row.label]


def _cell(r: RowResult, c: Column) -> str:
    """``"mean ± std [lo, hi]"`` (:meth:`Summary.format` and the bootstrap interval, if any)."""
    text = r.summaries[c.key].format(c.scale)
    ci = r.intervals.get(c.key, NO_INTERVAL).format(c.scale)
    return f"{text} {ci}" if ci else text


def _pair_cell(r: RowResult, a: Column, b: Column) -> str:
    """The within-row test (:meth:`Comparison.format`) and, if any, the difference's interval."""
    key = _pair_key(a, b)
    ci = r.pair_intervals.get(key, NO_INTERVAL).format(a.scale)
    text = r.pair_tests[key].format(a.scale)
    return f"{text} {ci}" if ci else text


def _cells(res: TableResult, r: RowResult) -> list[str]:
    """Key cells, variant, n, ours, paper: the cells of one row of the main table."""
    ours = [_cell(r, c) for c in res.spec.columns]
    ref = [_num(r.paper[c.key]) for c in res.spec.columns] if res.spec.has_paper else []
    n = str(r.n_seeds) if r.variant else "—"
    return [*_key_cells(r), r.variant or "—", n, *ours, *ref]


def _tested(res: TableResult) -> list[RowResult]:
    return [r for r in res.rows if r.tests is not None and r.variant is not None]


def notes(res: TableResult) -> list[str]:
    """The footnotes: units, seeds, the test and what it found, fallbacks, missing rows."""
    spec, ref = res.spec, res.reference
    out = [
        "Ours: mean ± sample std (ddof=1) over the seeds found (n; one seed: the mean alone); "
        "APs and ACE/MCE in percent, NLL in nats, RMSE in metres, motion metrics at the final "
        "step, ACE/MCE pooled over steps; (n=k): k seeds gave a number, n/a: none did (the motion "
        "metrics are undefined when the 70 % recall point is never reached). Paper: "
        f"{spec.paper_note}.",
        *_interval_note(res),
        f"Significance: each row vs {ref.row.label} (`{ref.variant or ref.row.experiments[0]}`), "
        "per column: two-sided paired t-test over the seeds both rows have (scipy.stats."
        "ttest_rel), Welch's t-test (ttest_ind, equal_var=False) when they share fewer than two "
        "seeds, none with one seed; Δ = row - reference in the table's units; "
        f"p is the test's own; Holm = Holm-adjusted within this table's family of "
        f"{_family_size(res, 'tests')} row-vs-reference tests (every row and column with a p; the "
        "CSV keeps both as _p and _p_holm); (n.s.) = not significant at "
        f"α={ALPHA:g} after the adjustment.",
    ]
    tested = [(r, c) for r in _tested(res) for c in spec.columns]
    valid = [(r, c) for r, c in tested if math.isfinite(r.tests[c.key].p)]
    sig = [(r, c) for r, c in valid if r.tests[c.key].significant]  # by the Holm-adjusted p
    if not tested:
        out.append("No comparison: the reference row or every other row lacks results.")
    elif not valid:
        out.append("No p-value: one seed per row, or no seed-to-seed variation.")
    elif not sig:
        out.append(
            f"None of the {len(valid)} tested differences is significant at α={ALPHA:g} after Holm."
        )
    else:
        listed = "; ".join(
            f"{r.row.label} {c.header} (Holm p={r.tests[c.key].p_holm:.3g})" for r, c in sig
        )
        out.append(
            f"Significant at α={ALPHA:g} after Holm: {len(sig)} of {len(valid)} tested: {listed}."
        )
    if spec.pairs:
        out.append(
            "Within-row: first column minus second for each row, over the seeds that gave both "
            "(paired t; Welch or none as above), and [lo, hi] its 95 % bootstrap interval over "
            "the test scenes (the difference taken draw by draw); positive means the scene "
            "output is above P_agg; "
            f"Holm-adjusted as a second family of {_family_size(res, 'pair_tests')} tests."
        )
    for r in res.rows:
        if r.variant and r.variant != r.row.experiments[0]:
            why = FALLBACK_NOTES.get(r.variant, "a fallback variant")
            out.append(
                f"Row {r.row.label} is filled by `{r.variant}` ({why}); "
                f"`{r.row.experiments[0]}` was not evaluated."
            )
    missing = [r for r in res.rows if r.variant is None]
    if missing:
        names = ", ".join(f"{r.row.label} (`{'`/`'.join(r.row.experiments)}`)" for r in missing)
        out.append(f"Not evaluated (no eval/<variant>/seed<k>/metrics.json), shown as —: {names}.")
    return out


def _interval_note(res: TableResult) -> list[str]:
    """The footnote on the ``[lo, hi]`` intervals, when the table has any."""
    draws = {i.draws for r in res.rows for i in r.intervals.values() if i.draws}
    if not draws:
        return []
    used = f"{min(draws)}" if len(draws) == 1 else f"{min(draws)} to {max(draws)}"
    return [
        "[lo, hi]: 95 % percentile bootstrap interval of the seed mean over the test scenes "
        f"({used} resamples of the scenes with replacement, the same draws for every row and "
        "seed; a draw on which a seed's metric is undefined is left out): how far the cell "
        "would move on another test set of the same size, for these trained networks. It does "
        "not include seed-to-seed variation (the ± and the tests do)."
    ]


def _family_size(res: TableResult, attr: str) -> int:
    """The number of tests with a p in the family ``attr`` (see :func:`_adjust`)."""
    return sum(math.isfinite(t.p) for r in res.rows for t in (getattr(r, attr) or {}).values())


def _md_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def render_markdown(res: TableResult) -> str:
    """The table, the significance table and the footnotes as Markdown."""
    spec = res.spec
    header = [
        *spec.key_headers,
        "variant",
        "n",
        *(c.header for c in spec.columns),
        *(f"paper {c.header}" for c in spec.columns if spec.has_paper),
    ]
    parts = [f"## {spec.caption}", "", _md_table(header, [_cells(res, r) for r in res.rows])]
    paired = [r for r in res.rows if r.pair_tests]
    if spec.pairs and paired:
        parts += [
            "",
            "Within each row, first column minus second, and p-value (paired over seeds):",
        ]
        parts += [""]
        head = ["row", *(f"{a.header} − {b.header}" for a, b in spec.pairs)]
        cells = [[r.row.label, *(_pair_cell(r, a, b) for a, b in spec.pairs)] for r in paired]
        parts.append(_md_table(head, cells))
    tested = _tested(res)
    if tested:
        ref = res.reference
        parts += ["", f"Difference to {ref.row.label} (`{ref.variant}`) and p-value:", ""]
        sig_rows = [
            [r.row.label, *(r.tests[c.key].format(c.scale) for c in spec.columns)] for r in tested
        ]
        parts.append(_md_table(["row", *(c.header for c in spec.columns)], sig_rows))
    parts += ["", *(f"{i}. {n}" for i, n in enumerate(notes(res), 1)), ""]
    return "\n".join(parts)


_LATEX_ESCAPES = {"_": r"\_", "%": r"\%", "&": r"\&", "#": r"\#", "—": "--", "±": r"$\pm$"}
_LATEX_ESCAPES |= {
    "Δ": r"$\Delta$",
    "α": r"$\alpha$",
    "λ": r"$\lambda$",
    "`": "",
    "<": "$<$",
    ">": "$>$",
}


def latex_escape(text: str) -> str:
    """Escape ``text`` for LaTeX (underscores, percent, the Unicode signs used here)."""
    return "".join(_LATEX_ESCAPES.get(ch, ch) for ch in text)


def _latex_tabular(colspec: str, head: list[str], rows: list[list[str]]) -> list[str]:
    out = [rf"\begin{{tabular}}{{{colspec}}}", r"\toprule", *head, r"\midrule"]
    out += [" & ".join(r) + r" \\" for r in rows]
    return [*out, r"\bottomrule", r"\end{tabular}"]


def render_latex(res: TableResult) -> str:
    """The table (booktabs; needs ``booktabs`` and ``graphicx``) with footnotes, and the
    significance table, as two ``table*`` floats."""
    spec = res.spec
    k, m = len(spec.key_headers), len(spec.columns)
    blocks = 2 if spec.has_paper else 1
    colspec = "c" * k + "|l|r|" + "|".join(["c" * m] * blocks)
    lead = [r"$\lambda_" + str(i + 1) + "$" for i in range(k)] if k > 1 else ["Model"]
    paper_head = (
        rf" & \multicolumn{{{m}}}{{c}}{{Paper ({spec.paper_label})}}" if spec.has_paper else ""
    )
    head = [
        " & ".join([""] * (k + 2))
        + rf" & \multicolumn{{{m}}}{{c{'|' if spec.has_paper else ''}}}"
        + r"{Ours (mean $\pm$ std over seeds)}"
        + paper_head
        + r" \\",
        " & ".join([*lead, "Variant", "$n$", *[c.latex for c in spec.columns] * blocks]) + r" \\",
    ]
    body = []
    for r in res.rows:
        cells = [latex_escape(x) for x in _cells(res, r)]
        if not r.row.lambdas:
            cells[0] = r.row.latex
        cells[k] = rf"\texttt{{{cells[k]}}}" if r.variant else cells[k]
        body.append(cells)
    out = [
        f"% generated by python -m pedpnp.cli.tables ({spec.name}); do not edit",
        r"\begin{table*}[t]",
        r"\centering",
        r"\resizebox{\textwidth}{!}{%",
        *_latex_tabular(colspec, head, body),
        "}",
        rf"\caption{{{latex_escape(spec.caption)}.}}",
        rf"\label{{tab:pedpnp_{spec.name}}}",
        r"\par\footnotesize",
        *(rf"({i}) {latex_escape(n)}\par" for i, n in enumerate(notes(res), 1)),
        r"\end{table*}",
    ]
    tested = _tested(res)
    if tested:
        sig_head = [" & ".join(["Row", *(c.latex for c in spec.columns)]) + r" \\"]
        sig_rows = [
            [latex_escape(r.row.label)]
            + [latex_escape(r.tests[c.key].format(c.scale)) for c in spec.columns]
            for r in tested
        ]
        out += [
            "",
            r"\begin{table*}[t]",
            r"\centering",
            r"\resizebox{\textwidth}{!}{%",
            *_latex_tabular("l|" + "c" * m, sig_head, sig_rows),
            "}",
            rf"\caption{{Difference to {latex_escape(res.reference.row.label)} and p-value "
            r"(two-sided, seed-level; see the footnotes above).}",
            rf"\label{{tab:pedpnp_{spec.name}_significance}}",
            r"\end{table*}",
        ]
    return "\n".join(out) + "\n"


CSV_FIELDS = ("mean", "std", "n", "ci_low", "ci_high", "paper", "delta", "p", "p_holm")


def _row_numbers(res: TableResult, r: RowResult) -> dict[str, float]:
    """``{<key>_<field>: value}`` of one row in display units (NaN: undefined)."""
    out: dict[str, float] = {}
    for c in res.spec.columns:
        s, t = r.summaries[c.key], (r.tests or {}).get(c.key)
        out[f"{c.key}_mean"] = s.mean * c.scale
        out[f"{c.key}_std"] = s.std * c.scale
        out[f"{c.key}_n"] = float(s.n)
        ci = r.intervals.get(c.key, NO_INTERVAL)
        out[f"{c.key}_ci_low"] = ci.low * c.scale
        out[f"{c.key}_ci_high"] = ci.high * c.scale
        out[f"{c.key}_paper"] = r.paper[c.key]
        out[f"{c.key}_delta"] = t.delta * c.scale if t else math.nan
        out[f"{c.key}_p"] = t.p if t else math.nan
        out[f"{c.key}_p_holm"] = t.p_holm if t else math.nan
    for a, b in res.spec.pairs:
        t = r.pair_tests.get(_pair_key(a, b))
        out[f"{_pair_key(a, b)}_delta"] = t.delta * a.scale if t else math.nan
        out[f"{_pair_key(a, b)}_p"] = t.p if t else math.nan
        out[f"{_pair_key(a, b)}_p_holm"] = t.p_holm if t else math.nan
        ci = r.pair_intervals.get(_pair_key(a, b), NO_INTERVAL)
        out[f"{_pair_key(a, b)}_ci_low"] = ci.low * a.scale
        out[f"{_pair_key(a, b)}_ci_high"] = ci.high * a.scale
    return out


def render_csv(res: TableResult) -> str:
    """One line per paper row: label, λ (loss table), variant, n_seeds, then per column
    ``<key>_mean, _std, _n, _ci_low, _ci_high, _paper, _delta, _p, _p_holm`` (empty: undefined
    or not evaluated)."""
    lam = list(LAMBDA_COLUMNS) if res.spec.rows[0].lambdas else []
    fields = ["row", *lam, "variant", "n_seeds"]
    fields += [f"{c.key}_{f}" for c in res.spec.columns for f in CSV_FIELDS]
    fields += [
        f"{_pair_key(a, b)}_{f}"
        for a, b in res.spec.pairs
        for f in ("delta", "p", "p_holm", "ci_low", "ci_high")
    ]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=fields, lineterminator="\n")
    w.writeheader()
    for r in res.rows:
        line: dict[str, Any] = {"row": r.row.label, "variant": r.variant or ""}
        line |= dict(zip(lam, r.row.lambdas or (), strict=False))
        line["n_seeds"] = r.n_seeds
        line |= {k: repr(v) if math.isfinite(v) else "" for k, v in _row_numbers(res, r).items()}
        w.writerow(line)
    return buf.getvalue()


def flat_metrics(results: Sequence[TableResult]) -> dict[str, float]:
    """``{"<table>/<variant>/<key>_<field>": value}`` over the evaluated rows, finite values only."""
    out: dict[str, float] = {}
    for res in results:
        for r in res.rows:
            if r.variant is None:
                continue
            prefix = f"{res.spec.name}/{r.name}"
            out[f"{prefix}/n_seeds"] = float(r.n_seeds)
            for k, v in _row_numbers(res, r).items():
                if math.isfinite(v) and not k.endswith("_paper"):
                    out[f"{prefix}/{k}"] = v
    return out


def make_tables(
    eval_dir: Path,
    out_dir: Path,
    paper_path: Path = DEFAULT_PAPER,
    metrics_path: Path | None = None,
    data: str = "simtown",
    detection_paper_path: Path | None = None,
) -> list[TableResult]:
    """Build and write every table of ``TABLE_SETS[data]``, and the flat metrics to
    ``metrics_path`` (default ``<out_dir>/metrics.json``); returns the :class:`TableResult`
    list. ``detection_paper_path`` defaults to :data:`DETECTION_PAPER_NAME` beside
    ``paper_path``."""
    if data not in TABLE_SETS:
        raise ReportError(f"unknown data {data!r}; allowed: {', '.join(TABLE_SETS)}")
    specs = TABLE_SETS[data]
    paths = {
        "tables": paper_path,
        "detection_nuscenes": detection_paper_path or paper_path.with_name(DETECTION_PAPER_NAME),
    }
    papers = {
        name: load_paper(path, specs, name)
        for name, path in paths.items()
        if any(spec.paper_file == name for spec in specs)
    }
    found = discover(eval_dir)
    n_seeds = sum(len(s) for s in found.values())
    progress(f"tables: {len(found)} variants, {n_seeds} seed folders in {eval_dir}")
    known = {v for spec in specs for row in spec.rows for v in row.experiments}
    for extra in sorted(set(found) - known):
        progress(f"tables: {eval_dir / extra} is in no table; ignored")
    metrics = {
        d: load_metrics(d / "metrics.json") for seeds in found.values() for d in seeds.values()
    }
    check_tree(metrics, found)
    boots = load_bootstraps(sorted(metrics))
    if boots:
        progress(f"tables: {len(boots)} of {len(metrics)} seed folders hold a bootstrap.npz")
    _say_undefined(metrics, [c.key for spec in specs for c in spec.columns])
    results = []
    for spec in specs:
        res = build_table(
            spec, found, metrics, papers[spec.paper_file], paths[spec.paper_file], boots
        )
        for suffix, text in (
            ("md", render_markdown(res)),
            ("tex", render_latex(res)),
            ("csv", render_csv(res)),
        ):
            atomic_write_text(out_dir / f"{spec.name}.{suffix}", text)
        done = sum(r.variant is not None for r in res.rows)
        progress(
            f"tables: {spec.name}: {done} of {len(res.rows)} rows evaluated -> "
            f"{out_dir / spec.name}.{{md,tex,csv}}"
        )
        results.append(res)
    flat = flat_metrics(results)
    metrics_path = metrics_path or out_dir / "metrics.json"
    atomic_write_text(metrics_path, json.dumps(flat, indent=1, sort_keys=True) + "\n")
    progress(f"tables: {len(flat)} values -> {metrics_path}")
    return results
