"""Forward + backward time and peak memory of one frame, per model and actor count.

    python benchmarks/forward_backward.py --scale paper --models sagnn fcn --actors 10 30 60

Each (model, actors) case runs in a fresh subprocess so its peak resident memory is its own. The
frame is random (LiDAR occupancy at 5 %, a random map, actors spread over the region): timings do not
depend on content. Writes JSON with machine info to ``benchmarks/results/``.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _instrument as ins
from _machine import write_results

HERE = Path(__file__).resolve().parent


def run_case(
    scale: str,
    model: str,
    actors: int,
    repeats: int,
    device: str,
    warmup: int = 1,
    overrides: list[str] | None = None,
) -> dict:
    """One case in this process: build from the composed config, time fwd+bwd; the timed steps run
    under the profiler (CPU) for the component split and conv FLOP/s (``_instrument``)."""
    import torch
    from hydra import compose, initialize_config_dir

    from pedpnp.training.factory import build

    with initialize_config_dir(version_base="1.3", config_dir=str(HERE.parent / "conf")):
        cfg = compose("config", overrides=[f"scale={scale}", f"model={model}", *(overrides or [])])
    _, module = build(cfg)
    ins.label_components(module)
    counter = ins.FlopCounter(module)
    module = module.to(device).train()
    lidar, raster, boxes, batch_idx, target = ins.random_frame(module, actors, device)

    def step() -> dict[str, float]:
        times = {}
        t0 = time.perf_counter()
        context = module.net.backbone(lidar, raster)
        scores, offsets = module.net.detector(context)
        t1 = time.perf_counter()
        out = module.net.head(context, boxes, batch_idx)
        with ins.region("losses"):
            nll, _ = out.motion.nll_world(target, boxes[:, :3])
            loss = nll.mean() + out.scene.mean() + scores.mean() + offsets.mean()
        t2 = time.perf_counter()
        loss.backward()
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        t3 = time.perf_counter()
        times.update(
            backbone_fwd_s=t1 - t0, head_fwd_s=t2 - t1, backward_s=t3 - t2, total_s=t3 - t0
        )
        module.zero_grad(set_to_none=True)
        return times

    for _ in range(warmup):
        step()
    runs, profs = [], []
    for _ in range(repeats):
        counter.reset()
        counter.enabled = True
        r, prof = ins.profiled(step)
        counter.enabled = False
        runs.append(r)
        profs.append(prof)
    i = min(range(repeats), key=lambda j: runs[j]["total_s"])
    best = runs[i]
    att = ins.attribute(profs[i])
    comps = sorted(set(att["fwd"]) | set(att["bwd"]))
    secs = {c: att["fwd"].get(c, 0.0) + att["bwd"].get(c, 0.0) for c in comps}
    share = {c: v / sum(secs.values()) for c, v in secs.items()}
    flops = {c: counter.fwd[c] + counter.bwd[c] for c in counter.fwd}
    gflops = {
        c: flops[c] / (share[c] * best["total_s"]) / 1e9 for c in flops if share.get(c, 0) > 0
    }
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    out = {
        "scale": scale,
        "model": model,
        "actors": actors,
        "overrides": overrides or [],
        "warmup_steps": warmup,
        **best,
        "peak_rss_mb": peak_mb,
        "split_share": share,
        "flops": flops,
        "gflop_per_s": gflops,
        "top_ops": ins.top_ops(profs[i], 8),
    }
    if "graph" in gflops:
        out["graph_vs_backbone_flops_per_s"] = gflops["graph"] / gflops["backbone"]
    if device.startswith("cuda"):
        out["peak_cuda_mb"] = torch.cuda.max_memory_allocated() / 2**20
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scale", default="paper")
    parser.add_argument("--models", nargs="+", default=["sagnn", "fcn"])
    parser.add_argument("--actors", nargs="+", type=int, default=[30])
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--warmup", type=int, default=1, help="untimed steps first")
    parser.add_argument("--case", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--out", default=str(HERE / "results"))
    args = parser.parse_args()
    if args.case:
        res = run_case(
            args.scale, args.models[0], args.actors[0], args.repeats, args.device, args.warmup
        )
        print(json.dumps(res))
        return
    results = []
    for model in args.models:
        for n in args.actors:
            cmd = [sys.executable, __file__, "--case", "--scale", args.scale, "--models", model]
            cmd += ["--actors", str(n), "--repeats", str(args.repeats), "--device", args.device]
            cmd += ["--warmup", str(args.warmup)]
            proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
            if proc.returncode != 0:
                print(proc.stderr[-3000:], file=sys.stderr)
                raise SystemExit(f"case {model} x {n} failed")
            res = json.loads(proc.stdout.strip().splitlines()[-1])
            print(
                f"{model:16s} actors={n:3d}  total {res['total_s']:.2f} s  (backbone fwd "
                f"{res['backbone_fwd_s']:.2f}, head fwd {res['head_fwd_s']:.2f}, backward "
                f"{res['backward_s']:.2f})  peak RSS {res['peak_rss_mb']:.0f} MB"
                + (
                    f"  graph/backbone FLOP/s {res['graph_vs_backbone_flops_per_s']:.2f}"
                    if "graph_vs_backbone_flops_per_s" in res
                    else ""
                ),
                flush=True,
            )
            results.append(res)
    write_results(args.out, f"forward_backward-{args.scale}", results)


if __name__ == "__main__":
    main()
