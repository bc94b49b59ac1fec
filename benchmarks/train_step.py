"""Training-step throughput per model on real SimTown batches, with the component split, achieved
FLOP/s, the backbone's conv roofline, evaluation cost and loader throughput.

    python benchmarks/train_step.py --scale cpu --models fcn sagnn --steps 5

Per model (one process, the same batches for every model, so ratios are within one run):

* ``frames_per_s``: median over ``--steps`` steps of forward (``PnPModule.training_step``: backbone,
  detector, target encoding and losses, the head on ground-truth boxes) + backward + Adam step.
* ``split``: one more step under ``torch.profiler``; seconds per component (forward + backward, see
  ``_instrument.attribute``) as shares of the profiled step: backbone, detector, head (per-actor
  encoding and outputs), graph (message passing), losses, optimizer, other.
* ``flops`` / ``gflop_per_s``: conv and linear FLOPs per component (warps excluded, backward 2x)
  over the component's time (its share times the median unprofiled step).
* ``roofline``: the backbone's conv shapes (same batch, channels, size) timed alone in this run;
  ``backbone_vs_microbench`` is the backbone's achieved FLOP/s over the microbenchmark's.
* ``eval``: ``PnPModule._eval_step`` (forward on detections + every test metric update) over
  ``--eval-batches`` test batches and one ``summary``; untrained models detect nothing at the
  default threshold, so the benchmark sets ``score_threshold=0`` (every frame then carries
  ``max_detections`` actors: a worst case). ``eval_vs_train`` = eval seconds / training seconds
  over the same number of frames. ``--ckpt PATH`` (one model) loads trained weights first and keeps
  the configured score threshold: the ratio for a trained model, evaluated on a copy taken
  before the timed training steps change the weights.

Options ``--channels-last``, ``--bf16`` (CPU autocast, what ``trainer.precision=bf16-mixed`` does),
``--compile`` (``torch.compile`` of the backbone) and ``--concat-f-actor`` (SA-GNN's F_actor on the
channel concatenation instead of the shared-receiver split, ``model.shared_receiver=false``; the
same parameters) measure each variant against a fresh default model, stepped in alternation. ``--loader`` also times a pass of the training loader with the configured
``num_workers`` (and ``--loader-workers``). Writes JSON with machine info to ``benchmarks/results/``.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import json
import platform
import statistics
import sys
import time
import warnings
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _instrument as ins
from _machine import machine_info

HERE = Path(__file__).resolve().parent
ALL_MODELS = [
    "fcn",
    "fcn_coordconv",
    "sagnn_no_scene",
    "sagnn_no_s2a",
    "sagnn",
    "spagnn",
    "stgat",
    "social_stgcnn",
    "drfnet",
    "multipath",
]


def compose(scale: str, model: str, overrides: list[str] | None = None) -> Any:
    """The composed training config, as ``pedpnp.train`` sees it."""
    from hydra import compose as hcompose
    from hydra import initialize_config_dir

    with initialize_config_dir(version_base="1.3", config_dir=str(HERE.parent / "conf")):
        return hcompose(
            "config", overrides=[f"scale={scale}", f"model={model}", *(overrides or [])]
        )


def time_loader(dm: Any, workers: int | None) -> dict[str, float]:
    """One full pass of the training loader; frames/s."""
    if workers is not None:
        dm.num_workers = workers
    loader = dm.train_dataloader()
    t0 = time.perf_counter()
    n = sum(b.num_frames for b in loader)
    dt = time.perf_counter() - t0
    return {"num_workers": dm.num_workers, "frames": n, "seconds": dt, "frames_per_s": n / dt}


class Stepper:
    """One model's training step (forward + backward + Adam) with optional variants."""

    def __init__(
        self,
        module: Any,
        bf16: bool = False,
        channels_last: bool = False,
        compile_: bool = False,
        concat_f_actor: bool = False,
    ) -> None:
        import torch

        self.module, self.bf16, self.channels_last = module.train(), bf16, channels_last
        if concat_f_actor:  # SA-GNN's F_actor on the concatenation (the form before the split)
            module.net.head.shared_receiver = False
        if channels_last:
            module.to(memory_format=torch.channels_last)
        if compile_:
            module.net.backbone.forward = torch.compile(module.net.backbone.forward)
        self.opt = module.configure_optimizers()

    def _prep(self, batch: Any) -> Any:
        import torch

        if self.channels_last:
            batch.lidar = batch.lidar.contiguous(memory_format=torch.channels_last)
            batch.map = batch.map.contiguous(memory_format=torch.channels_last)
        return batch

    def step(self, batch: Any, i: int = 0) -> float:
        """One step; returns the loss value."""
        import torch

        batch = self._prep(batch)
        self.opt.zero_grad(set_to_none=True)
        ctx = torch.autocast("cpu", dtype=torch.bfloat16) if self.bf16 else contextlib.nullcontext()
        with ctx:
            loss = self.module.training_step(batch, i)
        loss.backward()
        with ins.region("optimizer"):
            self.opt.step()
        return float(loss.detach())


def run_model(
    scale: str, model: str, batches: list, test_batches: list, args: argparse.Namespace
) -> dict:
    """Every measurement of one model (see the module docstring)."""
    import torch

    from pedpnp.training.factory import build

    torch.manual_seed(0)
    _, module = build(compose(scale, model))
    trained = None
    if args.ckpt:
        from pedpnp.core.checkpoint_file import load_checkpoint

        state = load_checkpoint(args.ckpt)
        module.load_state_dict(state["state_dict"])
        trained = copy.deepcopy(module)
    ins.label_components(module)
    counter = ins.FlopCounter(module)
    stepper = Stepper(module)
    frames = batches[0].num_frames
    stepper.step(batches[0])  # warm-up (oneDNN primitives, allocator)
    times = []
    for i in range(args.steps):
        t0 = time.perf_counter()
        stepper.step(batches[(i + 1) % len(batches)], i)
        times.append(time.perf_counter() - t0)
    step_s = statistics.median(times)
    counter.enabled = True
    t0 = time.perf_counter()
    _, prof = ins.profiled(lambda: stepper.step(batches[0]))
    prof_s = time.perf_counter() - t0
    counter.enabled = False
    att = ins.attribute(prof)
    comps = sorted(set(att["fwd"]) | set(att["bwd"]))
    secs = {c: att["fwd"].get(c, 0.0) + att["bwd"].get(c, 0.0) for c in comps}
    total = sum(secs.values())
    share = {c: s / total for c, s in secs.items()}
    flops = {c: counter.fwd[c] + counter.bwd[c] for c in counter.fwd}
    gflops = {c: flops[c] / (share[c] * step_s) / 1e9 for c in flops if share.get(c, 0) > 0}
    roofline = backbone_roofline(module, batches[0], counter.convs["backbone"], args.rounds)
    res = {
        "model": model,
        "frames_per_step": frames,
        "actors_per_step": int(batches[0].gt_boxes.shape[0]),
        "step_s": step_s,
        "step_s_each": times,
        "frames_per_s": frames / step_s,
        "profiled_step_s": prof_s,
        "split_s": secs,
        "split_share": share,
        "flops": flops,
        "gflop_per_s": gflops,
        "roofline": roofline,
        "top_ops": ins.top_ops(prof),
    }
    if "graph" in gflops:  # both from the same profiled step's shares
        res["graph_vs_backbone_flops_per_s"] = gflops["graph"] / gflops["backbone"]
    if test_batches:
        evaluated = module if trained is None else trained
        res["eval"] = run_eval(evaluated, test_batches, step_s / frames, trained is None)
    for name, kw in (
        ("channels_last", {"channels_last": True}),
        ("bf16", {"bf16": True}),
        ("compile", {"compile_": True}),
        ("concat_f_actor", {"concat_f_actor": True}),
    ):
        if name == "concat_f_actor" and not hasattr(module.net.head, "shared_receiver"):
            continue  # only SA-GNN heads have the split
        if getattr(args, name):
            res.setdefault("variants", {})[name] = run_variant(scale, model, batches, args, kw)
    return res


def backbone_roofline(module: Any, batch: Any, convs: list[tuple], rounds: int) -> dict:
    """The backbone alone (forward + backward on ``batch``) against its conv calls alone, timed in
    alternation; FLOP/s of both and their ratio."""
    import torch

    def backbone() -> float:
        t0 = time.perf_counter()
        out = module.net.backbone(batch.lidar, batch.map)
        out.backward(torch.ones_like(out))
        module.zero_grad(set_to_none=True)
        return time.perf_counter() - t0

    med = ins.interleaved({"backbone": backbone, "micro": ins.conv_microbench(convs)}, rounds)
    flops = ins.conv_flops(convs)
    return {
        "backbone_conv_flops": flops,
        "backbone_alone_s": med["backbone"],
        "microbench_s": med["micro"],
        "backbone_gflop_per_s": flops / med["backbone"] / 1e9,
        "microbench_gflop_per_s": flops / med["micro"] / 1e9,
        "backbone_vs_microbench": med["micro"] / med["backbone"],
    }


def run_variant(scale: str, model: str, batches: list, args: argparse.Namespace, kw: dict) -> dict:
    """A fresh fp32 model and a fresh model with the variant on, stepped in alternation on the same
    batches (so load affects both alike); median step times and the speed-up."""
    import torch

    from pedpnp.training.factory import build

    steppers = {}
    for name, opts in (("fp32", {}), ("variant", kw)):
        torch.manual_seed(0)
        steppers[name] = Stepper(build(compose(scale, model))[1], **opts)
    first, times = {}, {k: [] for k in steppers}
    for k, st in steppers.items():
        t0 = time.perf_counter()
        st.step(batches[0])  # warm-up (and compilation)
        first[k] = time.perf_counter() - t0
    for i in range(args.steps):
        for k, st in steppers.items():
            t0 = time.perf_counter()
            st.step(batches[(i + 1) % len(batches)], i)
            times[k].append(time.perf_counter() - t0)
    med = {k: statistics.median(v) for k, v in times.items()}
    return {
        "step_s": med["variant"],
        "fp32_step_s": med["fp32"],
        "speedup_vs_fp32": med["fp32"] / med["variant"],
        "step_s_each": times["variant"],
        "fp32_step_s_each": times["fp32"],
        "first_step_s": first["variant"],
    }


def run_eval(
    module: Any, test_batches: list, train_s_per_frame: float, keep_all: bool = True
) -> dict:
    """Evaluation over ``test_batches``: forward-only time, metric-update time, summary time;
    ``keep_all``: score threshold 0 (an untrained model's worst case)."""
    import dataclasses

    import torch

    module.eval()
    if keep_all:
        module.net.detection = dataclasses.replace(module.net.detection, score_threshold=0.0)
    for m in module.metrics["test"].values():
        m.reset()
    fwd, full, dets = [], [], 0
    with torch.no_grad():
        module(test_batches[0].lidar, test_batches[0].map)  # warm-up
        for b in test_batches:
            t0 = time.perf_counter()
            det, _ = module(b.lidar, b.map)
            fwd.append(time.perf_counter() - t0)
            dets += det.boxes.shape[0]
            t0 = time.perf_counter()
            module._eval_step(b, "test")
            full.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        module.summary("test")
        summary_s = time.perf_counter() - t0
    module.train()
    frames = sum(b.num_frames for b in test_batches)
    eval_s = sum(full) + summary_s
    return {
        "frames": frames,
        "detections_per_frame": dets / frames,
        "forward_s_per_frame": sum(fwd) / frames,
        "metric_update_s_per_frame": (sum(full) - sum(fwd)) / frames,
        "summary_s": summary_s,
        "eval_s_per_frame": eval_s / frames,
        "train_s_per_frame": train_s_per_frame,
        "eval_vs_train": eval_s / (train_s_per_frame * frames),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scale", default="cpu")
    ap.add_argument("--models", nargs="+", default=ALL_MODELS)
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--eval-batches", type=int, default=4)
    ap.add_argument("--rounds", type=int, default=3, help="roofline repeats (median)")
    ap.add_argument("--channels-last", action="store_true")
    ap.add_argument("--bf16", action="store_true")
    ap.add_argument("--compile", action="store_true")
    ap.add_argument(
        "--concat-f-actor",
        action="store_true",
        help="SA-GNN models: also step F_actor's concatenated form against the default split",
    )
    ap.add_argument("--loader", action="store_true")
    ap.add_argument("--loader-workers", nargs="*", type=int, default=[])
    ap.add_argument("--ckpt", help="trained weights (model.ckpt) of the one model in --models")
    ap.add_argument("--tag", default="", help="suffix of the output file name")
    ap.add_argument("--out", default=str(HERE / "results"))
    args = ap.parse_args()
    if args.ckpt and len(args.models) != 1:
        ap.error("--ckpt needs exactly one model in --models")
    warnings.filterwarnings("ignore", message=".*self.log.*")
    warnings.filterwarnings("ignore", message=".*self.trainer.*")

    from pedpnp.training.factory import build

    dm, _ = build(compose(args.scale, args.models[0]))
    dm.prepare_data()
    dm.setup("fit")
    it = iter(dm.train_dataloader())
    batches = [next(it) for _ in range(args.steps + 1)]
    test_it = iter(dm.test_dataloader())
    test_batches = [next(test_it) for _ in range(args.eval_batches)]
    results, loader = [], []
    for model in args.models:
        res = run_model(args.scale, model, batches, test_batches, args)
        sh = res["split_share"]
        print(
            f"{model:15s} {res['frames_per_s']:5.2f} frames/s (step {res['step_s']:.2f} s)  "
            + " ".join(f"{c} {sh[c]:.0%}" for c in sorted(sh, key=sh.get, reverse=True))
            + f"  backbone/microbench {res['roofline']['backbone_vs_microbench']:.2f}"
            + (
                f"  graph/backbone FLOP/s {res['graph_vs_backbone_flops_per_s']:.2f}"
                if "graph_vs_backbone_flops_per_s" in res
                else ""
            )
            + (f"  eval/train {res['eval']['eval_vs_train']:.2f}" if "eval" in res else ""),
            flush=True,
        )
        for v, r in res.get("variants", {}).items():
            print(f"    {v:14s} step {r['step_s']:.2f} s  speedup {r['speedup_vs_fp32']:.2f}x")
        results.append(res)
    if args.loader:
        for w in [None, *args.loader_workers]:
            loader.append(time_loader(dm, w))
            print(f"loader: {loader[-1]}", flush=True)
    summary: dict[str, Any] = {"scale": args.scale}
    rates = {r["model"]: r["frames_per_s"] for r in results}
    summary["fastest_model"] = max(rates, key=rates.get)
    if loader:
        summary["loader_vs_fastest_step"] = loader[0]["frames_per_s"] / max(rates.values())
    if "sagnn" in rates and "fcn" in rates:
        summary["sagnn_vs_fcn_step_time"] = rates["fcn"] / rates["sagnn"]
    print(json.dumps(summary))
    stamp = datetime.now(timezone.utc).strftime("%Y-%m-%d")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tag = f"-{args.tag}" if args.tag else ""
    path = out / f"{stamp}-train_step-{args.scale}{tag}-{platform.node() or 'host'}.json"
    payload = {"machine": machine_info(), "summary": summary, "results": results, "loader": loader}
    path.write_text(json.dumps(payload, indent=2) + "\n")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
