"""The information check over checkpoints: per row and pooled, paired by checkpoint.

Reads ``<row>/seed<k>/evidence.json`` (``python -m pedpnp.cli.evidence``, see ``run.sh``) and
writes ``table.md`` beside this file; rerunning it rebuilds ``table.md`` byte for byte.

Fixed before the runs (README.md): the primary endpoint is the test missed-pedestrian AP of
``P_agg`` fused with the evidence below the cut (speed and weight chosen on validation by that
AP) minus ``P_agg``'s; secondary, the test scene Avg. mAP of the fusion chosen on validation by
Avg. mAP minus ``P_agg``'s; each has its shifted-evidence control, and SA-GNN's own scene output
minus its ``P_agg`` is the comparison the information is for. Every p is a two-sided one-sample
t-test of the per-checkpoint differences (``x - P_agg`` paired by checkpoint), Holm-adjusted over
every test in the table; the 95 % CI is the t interval over checkpoints; ``mdd80`` the difference
that test detects with 80 % power.
"""

from __future__ import annotations

import json
from pathlib import Path

from pedpnp.report.stats import paired_table

HERE = Path(__file__).resolve().parent
ROWS = ("fcn_coordconv", "sagnn")
#: (map key in evidence.json, endpoint, label)
TESTS = (
    ("fused_by_missed_ap", "missed_ap", "missed-ped. AP: P_agg + evidence (chosen by it)"),
    ("shifted_by_missed_ap", "missed_ap", "missed-ped. AP: control, evidence shifted"),
    ("fused_by_avg_map", "avg_map", "Avg. mAP: P_agg + evidence (chosen by it)"),
    ("shifted_by_avg_map", "avg_map", "Avg. mAP: control, evidence shifted"),
    ("scene", "missed_ap", "missed-ped. AP: the network's scene output"),
    ("scene", "avg_map", "Avg. mAP: the network's scene output"),
)


def load(row: str) -> dict[int, dict]:
    """``{seed: evidence.json}`` of one row."""
    return {
        int(p.parent.name[4:]): json.loads(p.read_text())
        for p in sorted((HERE / row).glob("seed*/evidence.json"))
    }


def main() -> None:
    runs = {row: load(row) for row in ROWS}
    rows = []  # (label, group, x values, P_agg values)
    for key, endpoint, label in TESTS:
        groups = [r for r in ROWS if not (key == "scene" and r != "sagnn")]  # FCN: scene = P_agg
        pooled_x, pooled_a = [], []
        for row in groups:
            seeds = sorted(runs[row])
            x = [100 * runs[row][s]["test"][key][endpoint] for s in seeds]
            a = [100 * runs[row][s]["test"]["agg"][endpoint] for s in seeds]
            rows.append((label, row, x, a))
            pooled_x, pooled_a = pooled_x + x, pooled_a + a
        if len(groups) > 1:
            rows.append((label, "pooled", pooled_x, pooled_a))
    lines = paired_table(rows, ("comparison (test, points)", "row", "map", "P_agg"))
    lines += ["", "Per checkpoint: Δ vs P_agg [95 % scene-bootstrap CI], and the val choice:", ""]
    for row in ROWS:
        for seed, r in sorted(runs[row].items()):
            cells = []
            for key, endpoint in (("fused_by_missed_ap", "missed_ap"), ("fused_by_avg_map",
                                                                          "avg_map")):  # fmt: skip
                d = r["test_differences"][f"{key}-agg/{endpoint}"]
                sel = r["selected_on_val"][endpoint]
                cells.append(
                    f"{endpoint} {100 * d['mean']:+.2f} [{100 * d['lo']:+.2f}, "
                    f"{100 * d['hi']:+.2f}] (speed {sel['speed_m_s']:g}, weight {sel['weight']:g})"
                )
            lines.append(f"- {row} seed {seed}: " + "; ".join(cells))
    (HERE / "table.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
