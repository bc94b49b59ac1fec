"""Scene-metric update throughput (pixels/s) and peak memory: OccupancyAP (10000-bin histograms)
against torchmetrics' ``BinaryAveragePrecision(thresholds=1000)`` (one per future step) and
scikit-learn's ``average_precision_score`` on the same inputs.

Each method runs in a fresh subprocess so peak memory is its own: ``peak_rss_mb`` is the process
peak, ``growth_mb`` the peak minus the resident size just before the first update (inputs are
generated batch by batch from a seeded generator and dropped, so a streaming metric's growth
stays flat while sklearn, which needs every pixel at once, grows with the set). Two set sizes
(``--updates`` and 4x that) show whether memory is constant. Times cover ``update`` calls only
(and for sklearn its single call over everything); ``compute`` is timed separately.

    python benchmarks/metrics.py [--batch 2 --steps 10 --size 200 --updates 5]

Writes ``benchmarks/results/<date>-metrics-<host>.json``.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import resource
import socket
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import machine_info


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def _batches(n: int, shape: tuple[int, ...], seed: int = 0):
    import torch

    g = torch.Generator().manual_seed(seed)
    for _ in range(n):
        target = torch.rand(shape, generator=g) < 0.05
        probs = torch.sigmoid(2.0 * target.float() - 3.0 + torch.randn(shape, generator=g))
        yield probs, target


def worker(method: str, shape: tuple[int, ...], updates: int) -> dict:
    """One measurement in this process; returns a JSON-able dict."""
    import numpy as np
    from sklearn.metrics import average_precision_score
    from torchmetrics.classification import BinaryAveragePrecision

    from pedpnp.metrics import OccupancyAP

    steps = shape[1]
    next(_batches(1, shape, seed=1))  # warm up the generator and allocator
    base = _rss_mb()  # after imports: growth is the metric's and the data's
    t_update = 0.0
    if method == "pedpnp":
        metric = OccupancyAP(steps, 10000)
        for probs, target in _batches(updates, shape):
            t0 = time.perf_counter()
            metric.update(probs, target)
            t_update += time.perf_counter() - t0
        t0 = time.perf_counter()
        ap = metric.compute()["ap_per_step"].tolist()
        t_compute = time.perf_counter() - t0
    elif method == "torchmetrics":
        metrics = [BinaryAveragePrecision(thresholds=1000) for _ in range(steps)]
        for probs, target in _batches(updates, shape):
            t0 = time.perf_counter()
            for t, m in enumerate(metrics):
                m.update(probs[:, t].reshape(-1), target[:, t].reshape(-1).long())
            t_update += time.perf_counter() - t0
        t0 = time.perf_counter()
        ap = [float(m.compute()) for m in metrics]
        t_compute = time.perf_counter() - t0
    elif method == "sklearn":
        ps, ys = [], []
        for probs, target in _batches(updates, shape):  # what a non-streaming metric must keep
            ps.append(probs.transpose(0, 1).reshape(steps, -1).numpy())
            ys.append(target.transpose(0, 1).reshape(steps, -1).numpy())
        t0 = time.perf_counter()
        p, y = np.concatenate(ps, 1), np.concatenate(ys, 1)
        ap = [float(average_precision_score(y[t], p[t])) for t in range(steps)]
        t_update = time.perf_counter() - t0
        t_compute = 0.0
    else:
        raise ValueError(method)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    pixels = updates * int(np.prod(shape))
    return {
        "method": method,
        "updates": updates,
        "pixels": pixels,
        "update_s": t_update,
        "pixels_per_s": pixels / t_update,
        "compute_s": t_compute,
        "peak_rss_mb": peak,
        "growth_mb": peak - base,
        "ap_step1": ap[0],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--size", type=int, default=200, help="scene grid H = W")
    ap.add_argument("--updates", type=int, default=5)
    ap.add_argument("--worker", nargs=2, metavar=("METHOD", "UPDATES"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    shape = (args.batch, args.steps, args.size, args.size)
    if args.worker:
        print(json.dumps(worker(args.worker[0], shape, int(args.worker[1]))))
        return
    results = []
    for updates in (args.updates, 4 * args.updates):
        for method in ("pedpnp", "torchmetrics", "sklearn"):
            cmd = [sys.executable, __file__, "--batch", str(args.batch), "--steps",
                   str(args.steps), "--size", str(args.size), "--worker", method, str(updates)]  # fmt: skip
            out = subprocess.run(cmd, capture_output=True, text=True, check=True)
            res = json.loads(out.stdout.strip().splitlines()[-1])
            results.append(res)
            print(f"{method:>12} {updates:>3} updates: {res['pixels_per_s'] / 1e6:8.2f} Mpx/s, "
                  f"peak {res['peak_rss_mb']:7.1f} MB (+{res['growth_mb']:6.1f}), "
                  f"AP@step1 {res['ap_step1']:.4f}")  # fmt: skip
    by = {(r["method"], r["updates"]): r for r in results}
    ratios = {
        str(u): by[("pedpnp", u)]["pixels_per_s"] / by[("torchmetrics", u)]["pixels_per_s"]
        for u in (args.updates, 4 * args.updates)
    }
    sk = {
        str(u): by[("pedpnp", u)]["pixels_per_s"] / by[("sklearn", u)]["pixels_per_s"]
        for u in (args.updates, 4 * args.updates)
    }
    print(f"throughput ratio pedpnp / torchmetrics(1000 thr): {ratios}; / sklearn: {sk}")
    out = {
        "benchmark": "scene metric update throughput",
        "date": dt.datetime.now().isoformat(timespec="seconds"),
        "machine": machine_info(),
        "shape_per_update": list(shape),
        "results": results,
        "ratio_vs_torchmetrics": ratios,
        "ratio_vs_sklearn": sk,
    }
    path = Path(__file__).parent / "results"
    path.mkdir(exist_ok=True)
    name = f"{dt.date.today().isoformat()}-metrics-{socket.gethostname()[:16]}.json"
    (path / name).write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {path / name}")


if __name__ == "__main__":
    main()
