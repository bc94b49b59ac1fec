"""`loss.scene_grad_to_actors` true vs false: paired by seed, per model and pooled.

Reads ``eval/<model>-grad_<true|false>/seed<k>/metrics.json`` (the runs' own test metrics) and
writes ``table.md`` beside this file; rerunning it rebuilds ``table.md`` byte for byte.

Pre-registered before the runs: the primary endpoint is the test scene Avg. mAP
(``scene_avg_map``), the difference true − false paired by seed; the default is the setting with
the higher pooled mean of that difference. Secondary: P_agg Avg. mAP, final-step motion NLL, scene
ACE. Every p is a two-sided paired t-test over the seeds, Holm-adjusted over the family of all
tests in the table (4 endpoints × {sagnn, multipath, pooled}); the 95 % CI of a mean difference is
the t interval over its pairs. ``mdd80`` is the difference a paired t-test of this n and this
paired sd detects with 80 % power at α = 0.05 (noncentral t).
"""

from __future__ import annotations

import json
from pathlib import Path

from pedpnp.report.stats import paired_table

HERE = Path(__file__).resolve().parent
MODELS = ("sagnn", "multipath")
#: (key, label, scale): the primary endpoint first
ENDPOINTS = (
    ("scene_avg_map", "scene Avg. mAP (%)", 100.0),
    ("agg_avg_map", "P_agg Avg. mAP (%)", 100.0),
    ("motion_nll_final", "NLL, final step", 1.0),
    ("scene_ace", "scene ACE (%)", 1.0),
)


def load(model: str, grad: str) -> dict[int, dict]:
    """``{seed: metrics.json}`` of one arm."""
    out = {}
    for path in sorted((HERE / "eval" / f"{model}-grad_{grad}").glob("seed*/metrics.json")):
        out[int(path.parent.name[4:])] = json.loads(path.read_text())
    return out


def main() -> None:
    arms = {(m, g): load(m, g) for m in MODELS for g in ("true", "false")}
    rows = []  # (endpoint, group, true values, false values)
    for key, label, scale in ENDPOINTS:
        pooled_t, pooled_f = [], []
        for m in MODELS:
            seeds = sorted(set(arms[m, "true"]) & set(arms[m, "false"]))
            t = [arms[m, "true"][s][key] * scale for s in seeds]
            f = [arms[m, "false"][s][key] * scale for s in seeds]
            rows.append((label, m, t, f))
            pooled_t += t
            pooled_f += f
        rows.append((label, "pooled", pooled_t, pooled_f))
    lines = paired_table(rows, ("endpoint", "model", "true", "false"))
    lines += ["", "Within SA-GNN runs, scene − P_agg Avg. mAP (points), per seed:", ""]
    for g in ("true", "false"):
        per = {
            s: 100 * (v["scene_avg_map"] - v["agg_avg_map"]) for s, v in arms["sagnn", g].items()
        }
        cells = ", ".join(f"seed {s}: {d:+.2f}" for s, d in sorted(per.items()))
        lines.append(f"- `scene_grad_to_actors={g}`: {cells}")
    (HERE / "table.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
