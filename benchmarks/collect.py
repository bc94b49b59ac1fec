"""Merge one day's benchmark JSONs into ``<date>-<machine>.json`` and check the issue-#10 targets.

    python benchmarks/collect.py [--date 2026-12-13]

Reads ``benchmarks/results/<date>-<name>-<host>.json`` (simulate, metrics, train_step,
forward_backward, scaling) and writes ``<date>-<host>.json`` with every file under ``benchmarks`` and
a ``targets`` list: each target, the measured ratio, the threshold, met or not.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import machine_info

HERE = Path(__file__).resolve().parent


def _target(name: str, value: float | None, op: str, bound: float, note: str = "") -> dict:
    met = None if value is None else (value >= bound if op == ">=" else value <= bound)
    return {"target": name, "measured": value, "op": op, "bound": bound, "met": met, "note": note}


def targets(b: dict[str, Any]) -> list[dict]:
    """The issue's targets from the merged results (``None`` where a benchmark is missing)."""
    out = []
    ts = b.get("train_step-cpu", {})
    rows = {r["model"]: r for r in ts.get("results", [])}
    sag = rows.get("sagnn", {})
    ratio = ts.get("summary", {}).get("sagnn_vs_fcn_step_time")
    out.append(
        _target(
            "scale=cpu: SA-GNN message-passing FLOP/s / backbone FLOP/s",
            sag.get("graph_vs_backbone_flops_per_s"),
            ">=",
            0.5,
            f"SA-GNN / FCN step time {ratio:.2f}" if ratio else "",
        )
    )
    fb = {
        (r["model"], r["actors"]): r for r in b.get("forward_backward-paper", {}).get("results", [])
    }
    p30, f30 = fb.get(("sagnn", 30), {}), fb.get(("fcn", 30), {})
    pr = p30["total_s"] / f30["total_s"] if p30 and f30 else None
    out.append(
        _target(
            "scale=paper (30 actors): message-passing FLOP/s / backbone FLOP/s",
            p30.get("graph_vs_backbone_flops_per_s"),
            ">=",
            0.5,
            f"SA-GNN / FCN fwd+bwd time {pr:.2f}" if pr else "",
        )
    )
    bb = [r["roofline"]["backbone_vs_microbench"] for r in rows.values()]
    out.append(
        _target(
            "scale=cpu: backbone FLOP/s / same-shape conv microbenchmark (median over models)",
            sorted(bb)[len(bb) // 2] if bb else None,
            ">=",
            0.5,
            f"range {min(bb):.2f}-{max(bb):.2f}" if bb else "",
        )
    )
    out.append(
        _target(
            "scale=paper: SA-GNN fwd+bwd, 30 actors, peak RSS (GB)",
            p30["peak_rss_mb"] / 1024 if p30 else None,
            "<=",
            16.0,
        )
    )
    loader = ts.get("loader", [])
    lr = ts.get("summary", {}).get("loader_vs_fastest_step")
    out.append(
        _target(
            "data loading / fastest model's training frames/s (default workers)",
            lr,
            ">=",
            5.0,
            f"num_workers={loader[0]['num_workers']}, {loader[0]['frames_per_s']:.1f} frames/s"
            if loader
            else "",
        )
    )
    ev = {m: r["eval"]["eval_vs_train"] for m, r in rows.items() if "eval" in r}
    worst = max(ev, key=ev.get) if ev else None
    out.append(
        _target(
            "evaluation / training time over the same frames (worst model)",
            ev[worst] if worst else None,
            "<=",
            2.0,
            f"{worst}, untrained: every frame carries max_detections actors" if worst else "",
        )
    )
    return out


def variants(b: dict[str, Any]) -> list[dict]:
    """Speed-ups of ``train_step.py --bf16 / --channels-last / --compile`` runs over fp32."""
    out = []
    for name, res in sorted(b.items()):
        if not name.startswith("train_step-"):
            continue
        for r in res.get("results", []):
            for v, x in r.get("variants", {}).items():
                out.append(
                    {
                        "file": name,
                        "model": r["model"],
                        "variant": v,
                        **{k: x[k] for k in ("step_s", "fp32_step_s", "speedup_vs_fp32")},
                    }
                )
    return out


def _measured(t: dict) -> str:
    return "missing" if t["measured"] is None else f"{t['measured']:.2f}"


def _pct(x: float | None) -> str:
    return "–" if x is None else f"{x:.0%}".replace("%", " %")


def markdown(b: dict[str, Any], checked: list[dict]) -> str:
    """The README's tables (training step, how cost grows, targets) from the merged results."""
    lines = []
    ts = b.get("train_step-cpu", {})
    if ts:
        lines += [
            "| model | frames/s | backbone | graph | head | detector | losses | optimizer "
            "| backbone / conv microbench | graph / backbone FLOP/s | eval / train |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for r in ts["results"]:
            sh = r["split_share"]
            g = r.get("graph_vs_backbone_flops_per_s")
            cells = [f"`{r['model']}`", f"{r['frames_per_s']:.2f}"]
            cells += [_pct(sh.get(c)) for c in ("backbone", "graph", "head", "detector")]
            cells += [_pct(sh.get(c)) for c in ("losses", "optimizer")]
            cells += [f"{r['roofline']['backbone_vs_microbench']:.2f}"]
            cells += ["–" if g is None else f"{g:.2f}", f"{r['eval']['eval_vs_train']:.2f}"]
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    sc = b.get("scaling-cpu", {})
    if sc:
        models = list(dict.fromkeys(r["model"] for r in sc["actors"]))
        actors = sorted({r["actors"] for r in sc["actors"]})
        grids = [r["extent_m"] for r in sc["grid"] if r["model"] == models[0]]
        lines += [
            "| model | "
            + " | ".join(f"{a} actors" for a in actors)
            + " | linear fit | "
            + " | ".join(f"grid {e:g} m" for e in grids)
            + " |",
            "|" + "---|" * (2 + len(actors) + len(grids)),
        ]
        for m in models:
            fit = sc["fits"][m]
            cells = [f"`{m}`"] + [f"{r['total_s']:.2f} s" for r in sc["actors"] if r["model"] == m]
            cells.append(f"{fit['a']:.2f} s + {1e3 * fit['b']:.1f} ms/actor, R² {fit['r2']:.2f}")
            cells += [f"{r['total_s']:.2f} s" for r in sc["grid"] if r["model"] == m]
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    lines += ["| target | measured | bound | met? |", "|---|---|---|---|"]
    for t in checked:
        note = f" ({t['note']})" if t["note"] else ""
        state = {True: "met", False: "not met", None: "–"}[t["met"]]
        lines.append(
            f"| {t['target']} | {_measured(t)}{note} | {t['op']} {t['bound']:g} | {state} |"
        )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--date", default=datetime.now(timezone.utc).strftime("%Y-%m-%d"))
    ap.add_argument("--dir", default=str(HERE / "results"))
    ap.add_argument("--markdown", action="store_true", help="also print the README's tables")
    args = ap.parse_args()
    host = platform.node() or "host"
    folder = Path(args.dir)
    merged: dict[str, Any] = {}
    for p in sorted(folder.glob(f"{args.date}-*-{host}.json")):
        name = p.name[len(args.date) + 1 : -len(f"-{host}.json")]
        merged[name] = json.loads(p.read_text())
    result = {
        "machine": machine_info(),
        "benchmarks": merged,
        "targets": targets(merged),
        "variants": variants(merged),
    }
    path = folder / f"{args.date}-{host}.json"
    path.write_text(json.dumps(result, indent=2) + "\n")
    for t in result["targets"]:
        state = {True: "MET", False: "NOT MET", None: "-"}[t["met"]]
        print(f"{state:8s} {t['target']}: {_measured(t)} ({t['op']} {t['bound']}) {t['note']}")
    for v in result["variants"]:
        print(
            f"variant  {v['model']} {v['variant']}: step {v['fp32_step_s']:.2f} s -> "
            f"{v['step_s']:.2f} s, {v['speedup_vs_fp32']:.2f}x ({v['file']})"
        )
    print(f"wrote {path}")
    if args.markdown:
        print(markdown(merged, result["targets"]))


if __name__ == "__main__":
    main()
