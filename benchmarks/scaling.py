"""How one frame's forward + backward cost grows with the number of actors and with the grid size.

    python benchmarks/scaling.py --scale cpu --models fcn sagnn --actors 8 16 32 64 --extents 20 40 80

Uses :func:`forward_backward.run_case` (random frame, one warm-up, median of ``--repeats``), in this
process. Actors: at the scale's grid; a straight-line fit ``t = a + b n`` with its R^2 and the
edge count (the k-nearest graph bounds it by ``k n``). Grid: square ``extent`` metres at the
scale's resolution with ``--grid-actors`` actors; cost per input cell. Writes JSON with machine info
to ``benchmarks/results/``.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
from datetime import datetime, timezone
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import machine_info
from forward_backward import run_case

HERE = Path(__file__).resolve().parent


def linear_fit(xs: list[float], ys: list[float]) -> dict[str, float]:
    """Least squares ``y = a + b x``; ``a``, ``b`` and R^2."""
    n = len(xs)
    mx, my = sum(xs) / n, sum(ys) / n
    sxx = sum((x - mx) ** 2 for x in xs)
    b = sum((x - mx) * (y - my) for x, y in zip(xs, ys, strict=True)) / sxx
    a = my - b * mx
    ss_res = sum((y - a - b * x) ** 2 for x, y in zip(xs, ys, strict=True))
    ss_tot = sum((y - my) ** 2 for y in ys) or 1.0
    return {"a": a, "b": b, "r2": 1 - ss_res / ss_tot}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scale", default="cpu")
    ap.add_argument("--models", nargs="+", default=["fcn", "sagnn"])
    ap.add_argument("--actors", nargs="+", type=int, default=[8, 16, 32, 64])
    ap.add_argument("--extents", nargs="+", type=float, default=[20.0, 40.0, 80.0])
    ap.add_argument("--grid-actors", type=int, default=16)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--out", default=str(HERE / "results"))
    args = ap.parse_args()

    import torch

    from pedpnp.models.layers import knn_radius_graph

    results: dict = {"actors": [], "grid": [], "fits": {}}
    for model in args.models:
        ts = []
        for n in args.actors:
            r = run_case(args.scale, model, n, args.repeats, "cpu")
            xy = torch.rand(n, 2) * 40 - 20
            r["edges"] = int(knn_radius_graph(xy, torch.zeros(n, dtype=torch.long))[0].numel())
            results["actors"].append(r)
            ts.append(r["total_s"])
            print(f"{model:8s} actors {n:3d}: {r['total_s']:.2f} s, {r['edges']} edges", flush=True)
        fit = linear_fit([float(n) for n in args.actors], ts)
        results["fits"][model] = fit
        print(f"{model:8s} t = {fit['a']:.2f} + {fit['b']:.4f} n  (R^2 {fit['r2']:.3f})")
        for ext in args.extents:
            h = ext / 2
            ov = [f"grid.x_min={-h}", f"grid.x_max={h}", f"grid.y_min={-h}", f"grid.y_max={h}"]
            r = run_case(args.scale, model, args.grid_actors, args.repeats, "cpu", overrides=ov)
            r["extent_m"] = ext
            results["grid"].append(r)
            print(f"{model:8s} grid {ext:4.0f} m: {r['total_s']:.2f} s", flush=True)
    stamp = datetime.now(timezone.utc).strftime("%Y-%m-%d")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{stamp}-scaling-{args.scale}-{platform.node() or 'host'}.json"
    path.write_text(json.dumps({"machine": machine_info(), **results}, indent=2) + "\n")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
