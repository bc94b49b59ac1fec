"""SA-GNN head forward + backward: F_actor's shared-receiver split against the concatenated form.

    python benchmarks/sagnn_split.py --scales cpu paper --actors 10 30 60
    python benchmarks/sagnn_split.py --quick --scales cpu --actors 10   # 1 round: does it run

Per (scale, actors) one head is built from the composed config (``model=sagnn``, as
``forward_backward.py`` builds it) and stepped in ONE process with ``shared_receiver`` toggled on the
same module (same parameters, same inputs), the two forms alternating (``--rounds`` rounds after
``--warmup`` untimed steps of each; the order flips every round so neither always runs second). A
step is the head's forward on a random context ``(1, C, H_s, W_s)`` and ``actors`` random boxes
(spread over the region as in ``forward_backward.py``), the motion NLL + scene mean, and backward;
the backbone is not run (it is the same for both forms). Reported per form: median step time, the
bytes autograd saves for backward (``_instrument.SavedBytes``, the activation memory a step holds),
and on CUDA the median peak allocated memory of a step; ``max_abs_diff`` checks that the forms agree.
Writes JSON with machine info to ``benchmarks/results/`` and prints old ms, new ms, new / old.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _instrument as ins
from _machine import write_results

HERE = Path(__file__).resolve().parent
FORMS = {"concat": False, "split": True}  # old, new: the value of SAGNNHead.shared_receiver


def build_case(scale: str, actors: int, device: str, seed: int = 0) -> tuple:
    """The SA-GNN head of ``scale`` and one random frame: ``(head, context, boxes, batch_idx, target)``.

    ``context (1, C, H_s, W_s)``, ``boxes (actors, 5)``, ``batch_idx (actors,)``, ``target (actors,
    T, 2)`` (world xy, 0.5 m off each actor, as in ``forward_backward.run_case``).
    """
    import torch
    from hydra import compose, initialize_config_dir

    from pedpnp.training.factory import build

    with initialize_config_dir(version_base="1.3", config_dir=str(HERE.parent / "conf")):
        cfg = compose("config", overrides=[f"scale={scale}", "model=sagnn"])
    _, module = build(cfg)
    head = module.net.head.to(device).train()
    grid = module.input_grid
    g = torch.Generator().manual_seed(seed)
    c_in = head.actor_init[0].in_channels - (2 if head.coordconv else 0)
    context = torch.randn(1, c_in, *head.scene_grid.shape, generator=g).to(device)
    boxes = torch.zeros(actors, 5)
    boxes[:, 0] = grid.x_min + 4 + torch.rand(actors, generator=g) * (grid.x_max - grid.x_min - 8)
    boxes[:, 1] = grid.y_min + 4 + torch.rand(actors, generator=g) * (grid.y_max - grid.y_min - 8)
    boxes[:, 2] = torch.rand(actors, generator=g) * 6.28 - 3.14
    boxes[:, 3:] = 0.6
    boxes = boxes.to(device)
    batch_idx = torch.zeros(actors, dtype=torch.long, device=device)
    target = boxes[:, None, :2].expand(-1, module.num_steps, -1) + 0.5
    return head, context, boxes, batch_idx, target


def run_case(scale: str, actors: int, rounds: int, warmup: int, device: str) -> dict:
    """Alternate the two forms on one head; median seconds (and CUDA peak MB) per form."""
    import torch

    from pedpnp.models.layers import knn_radius_graph

    head, context, boxes, batch_idx, target = build_case(scale, actors, device)
    cuda = device.startswith("cuda")

    saved = ins.SavedBytes()
    saved_mb: dict[str, float] = {}

    def step(shared: bool) -> tuple[float, float | None, torch.Tensor]:
        head.shared_receiver = shared
        if cuda:
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
        t0 = time.perf_counter()
        with saved.recording():
            out = head(context, boxes, batch_idx)
            nll, _ = out.motion.nll_world(target, boxes[:, :3])
            loss = nll.mean() + out.scene.mean()
        saved_mb["split" if shared else "concat"] = sum(saved.bytes.values()) / 2**20
        loss.backward()
        if cuda:
            torch.cuda.synchronize()
        dt = time.perf_counter() - t0
        peak = torch.cuda.max_memory_allocated() / 2**20 if cuda else None
        head.zero_grad(set_to_none=True)
        return dt, peak, out.motion.logits.detach()

    logits = {}
    for _ in range(warmup):
        for name, shared in FORMS.items():
            logits[name] = step(shared)[2]
    times: dict[str, list[float]] = {name: [] for name in FORMS}
    peaks: dict[str, list[float]] = {name: [] for name in FORMS}
    order = list(FORMS)
    for _ in range(rounds):
        for name in order:
            dt, peak, logits[name] = step(FORMS[name])
            times[name].append(dt)
            if peak is not None:
                peaks[name].append(peak)
        order.reverse()
    old, new = (statistics.median(times[n]) for n in FORMS)
    src, _ = knn_radius_graph(boxes[:, :2], batch_idx, head.neighbours, head.radius)
    res = {
        "scale": scale,
        "actors": actors,
        "edges": int(src.numel()),
        "rounds": rounds,
        "warmup_steps": warmup,
        "concat_s": old,
        "split_s": new,
        "split_over_concat": new / old,
        "times_s": times,
        "max_abs_diff": (logits["split"] - logits["concat"]).abs().max().item(),
        "saved_for_backward_mb": saved_mb,
    }
    if cuda:
        res["peak_cuda_mb"] = {n: statistics.median(v) for n, v in peaks.items()}
    return res


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scales", nargs="+", default=["cpu", "paper"])
    parser.add_argument("--actors", nargs="+", type=int, default=[10, 30, 60])
    parser.add_argument(
        "--rounds", type=int, default=5, help="timed rounds, each form once per round"
    )
    parser.add_argument("--warmup", type=int, default=1, help="untimed steps of each form first")
    parser.add_argument("--quick", action="store_true", help="1 round, no warm-up: a smoke run")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--out", default=str(HERE / "results"))
    args = parser.parse_args()
    rounds, warmup = (1, 0) if args.quick else (args.rounds, args.warmup)
    results = []
    print(
        f"{'scale':6s} {'actors':>6s} {'old ms':>10s} {'new ms':>10s} {'new/old':>8s}", flush=True
    )
    for scale in args.scales:
        for n in args.actors:
            res = run_case(scale, n, rounds, warmup, args.device)
            mem = res.get("peak_cuda_mb")
            print(
                f"{scale:6s} {n:6d} {1e3 * res['concat_s']:10.1f} {1e3 * res['split_s']:10.1f} "
                f"{res['split_over_concat']:8.3f}"
                + (f"   peak MB {mem['concat']:.0f} -> {mem['split']:.0f}" if mem else "")
                + f"   saved MB {res['saved_for_backward_mb']['concat']:.0f} -> "
                f"{res['saved_for_backward_mb']['split']:.0f}"
                + f"   |diff| {res['max_abs_diff']:.1e}",
                flush=True,
            )
            results.append(res)
    tag = "-".join(args.scales) + "-" + "-".join(map(str, args.actors))
    tag += "-quick" if args.quick else ""
    write_results(args.out, f"sagnn_split-{tag}", results)


if __name__ == "__main__":
    main()
