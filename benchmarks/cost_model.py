"""SA-GNN's cost by component: forward + backward FLOPs, seconds and saved-activation bytes of one
training step, per part of Algorithm 1.

    python benchmarks/cost_model.py --scale paper --actors 30
    python benchmarks/cost_model.py --scale cpu --actors 30 --repeats 3

One frame, the full network (backbone, detector, SA-GNN head, the losses' motion and scene terms)
built from the composed config (``model=sagnn``), random content as in ``forward_backward.py``.
Components are the head's submodules and warps named as in the paper (``_instrument.label_sagnn``):
``F_emb``, ``F_actor`` (per edge; the shared-receiver split counted as it runs), ``F_deconv``,
``U_actor`` (the ConvGRU, called twice per round: after the actor-to-actor and the scene-to-actor
message), ``F_instance``, ``U_scene``, ``F_scene``, ``F_deconv_scene``, ``O_actor``, ``O_scene``,
the warps (``RoI`` = rotated RoIAlign of the context and of ``h_S``, ``warp_a2a``, ``warp_a2s``,
``P_agg``), ``graph`` (what the message functions do outside those parts: gathers, the max-scatter,
the scene canvas) and the coarse labels of ``_instrument.label_components``.

Per component: FLOPs (conv/linear, forward + backward as in ``_instrument.FlopCounter``; warps and
element-wise ops are not counted), seconds from one profiled step (the fastest of ``--repeats``;
backward charged to the forward op with the same sequence number), the share of the step, GFLOP/s,
and the bytes autograd saves for backward (``_instrument.SavedBytes``: the activation memory a step
holds). Writes JSON with machine info to ``benchmarks/results/`` and prints a table.
"""

from __future__ import annotations

import argparse
import resource
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _instrument as ins
from _machine import write_results

HERE = Path(__file__).resolve().parent


def run(scale: str, actors: int, repeats: int, warmup: int, device: str) -> dict:
    """One (scale, actors) case in this process; see the module docstring."""
    import torch
    from hydra import compose, initialize_config_dir

    from pedpnp.models.layers import knn_radius_graph
    from pedpnp.training.factory import build

    with initialize_config_dir(version_base="1.3", config_dir=str(HERE.parent / "conf")):
        cfg = compose("config", overrides=[f"scale={scale}", "model=sagnn"])
    _, module = build(cfg)
    ins.label_components(module)
    counter = ins.FlopCounter(module)
    labels = ins.label_sagnn(module.net.head)
    saved = ins.SavedBytes()
    module = module.to(device).train()
    lidar, raster, boxes, batch_idx, target = ins.random_frame(module, actors, device)

    def step() -> float:
        t0 = time.perf_counter()
        with saved.recording():
            context = module.net.backbone(lidar, raster)
            scores, offsets = module.net.detector(context)
            out = module.net.head(context, boxes, batch_idx)
            with ins.region("losses"):
                nll, _ = out.motion.nll_world(target, boxes[:, :3])
                loss = nll.mean() + out.scene.mean() + scores.mean() + offsets.mean()
        loss.backward()
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        module.zero_grad(set_to_none=True)
        return time.perf_counter() - t0

    for _ in range(warmup):
        step()
    best = None
    for _ in range(repeats):
        counter.reset()
        counter.enabled = True
        total, prof = ins.profiled(step)
        counter.enabled = False
        if best is None or total < best[0]:
            best = (total, prof, dict(saved.bytes))
    total, prof, saved_bytes = best
    att = ins.attribute(prof, labels)
    comps = sorted(set(att["fwd"]) | set(att["bwd"]) | set(counter.fwd) | set(saved_bytes))
    secs = {c: att["fwd"].get(c, 0.0) + att["bwd"].get(c, 0.0) for c in comps}
    timed = sum(secs.values()) or 1.0
    src, _ = knn_radius_graph(
        boxes[:, :2], batch_idx, module.net.head.neighbours, module.net.head.radius
    )
    rows = {}
    for c in comps:
        flops = counter.fwd.get(c, 0) + counter.bwd.get(c, 0)
        share = secs[c] / timed
        rows[c] = {
            "flops": flops,
            "fwd_s": att["fwd"].get(c, 0.0),
            "bwd_s": att["bwd"].get(c, 0.0),
            "share": share,
            "gflop_per_s": flops / (share * total) / 1e9 if flops and share > 0 else None,
            "saved_mb": saved_bytes.get(c, 0) / 2**20,
        }
    return {
        "scale": scale,
        "model": "sagnn",
        "actors": actors,
        "edges": int(src.numel()),
        "repeats": repeats,
        "warmup_steps": warmup,
        "total_s": total,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "components": rows,
        "top_ops": ins.top_ops(prof, 10),
    }


def print_table(res: dict) -> None:
    """Components by share of the step, then the totals."""
    rows = sorted(res["components"].items(), key=lambda kv: -kv[1]["share"])
    flops = sum(r["flops"] for _, r in rows) or 1
    print(
        f"{res['scale']} scale, {res['actors']} actors, {res['edges']} edges: "
        f"{res['total_s']:.2f} s per step, peak RSS {res['peak_rss_mb']:.0f} MB"
    )
    print(
        f"{'component':16s} {'GFLOP':>9s} {'FLOP %':>7s} {'time %':>7s} {'GFLOP/s':>8s} {'saved MB':>9s}"
    )
    for name, r in rows:
        gfs = f"{r['gflop_per_s']:8.1f}" if r["gflop_per_s"] else f"{'–':>8s}"
        print(
            f"{name:16s} {r['flops'] / 1e9:9.1f} {100 * r['flops'] / flops:6.1f}% "
            f"{100 * r['share']:6.1f}% {gfs} {r['saved_mb']:9.1f}"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scale", default="paper")
    parser.add_argument("--actors", nargs="+", type=int, default=[30])
    parser.add_argument("--repeats", type=int, default=1, help="profiled steps; the fastest counts")
    parser.add_argument("--warmup", type=int, default=0, help="untimed steps first")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--out", default=str(HERE / "results"))
    args = parser.parse_args()
    results = []
    for n in args.actors:
        res = run(args.scale, n, args.repeats, args.warmup, args.device)
        print_table(res)
        results.append(res)
    write_results(args.out, f"cost_model-{args.scale}", results)


if __name__ == "__main__":
    main()
