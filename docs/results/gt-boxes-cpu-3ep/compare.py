"""`curriculum.gt_boxes` all vs detectable: paired t-tests over seeds of the test metrics in test/."""

import json
import statistics as st
from pathlib import Path

from scipy import stats

HERE = Path(__file__).resolve().parent
KEYS = ["scene_avg_map", "agg_avg_map", "scene_final_map", "missed_scene_prob", "missed_agg_prob",
        "missed_scene_recall", "motion_nll", "det_ap_0.5", "op_recall", "op_threshold"]  # fmt: skip


def load(group: str) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted(HERE.glob(f"test/{group}_seed*.json"))]


def main() -> None:
    a, d = load("all"), load("detectable")
    print(
        f"| metric | all (mean ± sd, n={len(a)}) | detectable | Δ all − detectable | p (paired t) |"
    )
    print("|---|---|---|---|---|")
    for k in KEYS:
        x, y = [m[k] for m in a], [m[k] for m in d]
        p = stats.ttest_rel(x, y).pvalue
        print(f"| {k} | {st.mean(x):.4f} ± {st.stdev(x):.4f} | {st.mean(y):.4f} ± {st.stdev(y):.4f} "
              f"| {st.mean(x) - st.mean(y):+.4f} | {p:.3f} |")  # fmt: skip


if __name__ == "__main__":
    main()
