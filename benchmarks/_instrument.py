"""Benchmark instrumentation: component labels, conv FLOP counts, profile attribution, roofline.

Nothing here changes the model: labels are ``torch.profiler.record_function`` ranges entered by
module hooks and instance-method wrappers the benchmark installs on its own model object.

* :func:`label_components` labels ``backbone``, ``detector``, ``head`` (with ``graph``, the message
  passing, nested inside it) and the loss functions of :mod:`pedpnp.training.module` (``losses``).
* :class:`FlopCounter` counts ``2 * C_in/groups * C_out * k_h * k_w * H_out * W_out`` per sample for
  every ``Conv1d/2d``, ``ConvTranspose2d`` and ``Linear`` call, under the innermost active label.
  Backward is counted as 1x forward (weight gradient) plus 1x forward when the input needs a
  gradient. Warps (``grid_sample``), norms and element-wise ops are not counted.
* :func:`attribute` turns one ``torch.profiler`` run into seconds per label, forward and backward:
  a backward node is charged to the label of the forward op with the same sequence number.
* :func:`conv_microbench` times the recorded conv shapes alone (forward + backward) in this process.
"""

from __future__ import annotations

import contextlib
import functools
import statistics
import time
from collections import Counter, defaultdict
from collections.abc import Callable, Iterator
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn
from torch.profiler import ProfilerActivity, profile, record_function

LABELS = ("backbone", "detector", "head", "graph", "losses", "optimizer")
_STACK: list[str] = []  # the active labels, innermost last (FLOP attribution)
GRAPH_BASELINES = ("SpAGNNHead", "STGATHead", "SocialSTGCNNHead")


@contextlib.contextmanager
def region(name: str) -> Iterator[None]:
    """A labelled profiler range that the FLOP counter also sees."""
    _STACK.append(name)
    try:
        with record_function(name):
            yield
    finally:
        _STACK.pop()


def _wrap(fn: Callable, name: str) -> Callable:
    @functools.wraps(fn)
    def inner(*args: Any, **kwargs: Any) -> Any:
        with region(name):
            return fn(*args, **kwargs)

    return inner


def _label_module(mod: nn.Module, name: str) -> None:
    mod.forward = _wrap(mod.forward, name)  # instance attribute: this object only


def label_components(module: nn.Module) -> None:
    """Install the labels on ``module`` (a :class:`~pedpnp.training.module.PnPModule`) and wrap the loss
    functions that :mod:`pedpnp.training.module` calls (module globals, restored by nobody: benchmarks
    are their own processes)."""
    import pedpnp.training.module as lm

    _label_module(module.net.backbone, "backbone")
    _label_module(module.net.detector, "detector")
    _label_module(module.net.head, "head")
    head = module.net.head
    for meth in ("_actor_to_actor", "_actor_to_scene", "_scene_to_actor"):
        if hasattr(head, meth):
            setattr(head, meth, _wrap(getattr(head, meth), "graph"))
    if type(head).__name__ in GRAPH_BASELINES:
        head.predict = _wrap(head.predict, "graph")
    for fn in (
        "encode_targets",
        "detection_class_loss",
        "detection_reg_loss",
        "motion_nll_loss",
        "scene_occupancy_loss",
    ):
        if hasattr(lm, fn) and not getattr(getattr(lm, fn), "_labelled", False):
            wrapped = _wrap(getattr(lm, fn), "losses")
            wrapped._labelled = True  # type: ignore[attr-defined]
            setattr(lm, fn, wrapped)


#: SA-GNN's parts, named as in the paper (Algorithm 1): head submodule -> label.
SAGNN_MODULES = {
    "actor_init": "actor_init",
    "f_emb": "F_emb",
    "f_deconv": "F_deconv",
    "u_actor": "U_actor",
    "scene_init": "scene_init",
    "f_instance": "F_instance",
    "u_scene": "U_scene",
    "f_scene": "F_scene",
    "f_deconv_scene": "F_deconv_scene",
    "o_actor": "O_actor",
    "o_scene": "O_scene",
}
#: The warps and resamplings (module-level functions of ``pedpnp.models.heads.sagnn``) -> label.
SAGNN_FUNCTIONS = {
    "rotated_roi_align": "RoI",
    "actor_to_actor": "warp_a2a",
    "actor_to_scene": "warp_a2s",
    "aggregate_occupancy": "P_agg",
    "knn_radius_graph": "graph_build",
}
SAGNN_LABELS = (
    *SAGNN_MODULES.values(),
    "F_actor",
    *SAGNN_FUNCTIONS.values(),
)


def label_sagnn(head: nn.Module) -> tuple[str, ...]:
    """Label SA-GNN's components on ``head`` (this object's submodules and ``_f_actor``) and in
    the head module's namespace (its warps; module globals, restored by nobody). Install after
    :class:`FlopCounter` so that the counter's split-conv count sees the ``F_actor`` label.
    Returns every label name, the component labels first."""
    import pedpnp.models.heads.sagnn as sg

    for attr, name in SAGNN_MODULES.items():
        if hasattr(head, attr):
            _label_module(getattr(head, attr), name)
    head._f_actor = _wrap(head._f_actor, "F_actor")
    for fn, name in SAGNN_FUNCTIONS.items():
        if not getattr(getattr(sg, fn), "_labelled", False):
            wrapped = _wrap(getattr(sg, fn), name)
            wrapped._labelled = True  # type: ignore[attr-defined]
            setattr(sg, fn, wrapped)
    return (*SAGNN_LABELS, *LABELS)


class SavedBytes:
    """Bytes of the tensors autograd saves for backward, per innermost label: what a training
    step holds between forward and backward (each storage counted once, at its first save)."""

    def __init__(self) -> None:
        self.bytes: Counter[str] = Counter()
        self._seen: set[tuple[int, int]] = set()

    def _pack(self, t: torch.Tensor) -> torch.Tensor:
        key = (t.untyped_storage().data_ptr(), t.untyped_storage().nbytes())
        if key not in self._seen:
            self._seen.add(key)
            self.bytes[_STACK[-1] if _STACK else "other"] += key[1]
        return t

    @contextlib.contextmanager
    def recording(self) -> Iterator[None]:
        """Count while active (one step's forward)."""
        self.bytes.clear()
        self._seen.clear()
        with torch.autograd.graph.saved_tensors_hooks(self._pack, lambda t: t):
            yield


class FlopCounter:
    """Forward hooks on conv/linear layers: FLOPs per label and the conv calls per label."""

    def __init__(self, module: nn.Module) -> None:
        self.fwd: Counter[str] = Counter()
        self.bwd: Counter[str] = Counter()
        self.convs: dict[str, list[tuple]] = defaultdict(list)
        self.enabled = False
        self._handles = [
            m.register_forward_hook(self._hook)
            for m in module.modules()
            if isinstance(m, (nn.Conv1d, nn.Conv2d, nn.ConvTranspose2d, nn.Linear))
        ]
        for m in module.modules():  # SA-GNN's split F_actor runs its first conv as F.conv2d
            if hasattr(m, "shared_receiver") and hasattr(m, "_f_actor"):
                m._f_actor = self._counted_f_actor(m, m._f_actor)

    def _counted_f_actor(self, head: nn.Module, f_actor: Callable[..., Any]) -> Callable[..., Any]:
        """``head._f_actor`` that also counts the split first conv (receiver half on the ``N``
        nodes, sender half on the ``E`` edges), which no module hook sees."""

        def counted(emb: torch.Tensor, warped: torch.Tensor, dst: torch.Tensor) -> torch.Tensor:
            if self.enabled and head.shared_receiver:
                conv = head.f_actor.net[0]
                k, s, p = conv.kernel_size[0], conv.stride[0], conv.padding[0]
                side = (emb.shape[-1] + 2 * p - k) // s + 1
                per_row = 2 * emb.shape[1] * conv.out_channels * k * k * side * side
                flops = per_row * (emb.shape[0] + warped.shape[0])
                label = _STACK[-1] if _STACK else "other"
                self.fwd[label] += flops
                self.bwd[label] += flops * (2 if warped.requires_grad else 1)
            return f_actor(emb, warped, dst)

        return counted

    def reset(self) -> None:
        self.fwd.clear()
        self.bwd.clear()
        self.convs.clear()

    def _hook(self, mod: nn.Module, inputs: tuple, output: torch.Tensor) -> None:
        if not self.enabled:
            return
        x = inputs[0]
        label = _STACK[-1] if _STACK else "other"
        if isinstance(mod, nn.Linear):
            flops = 2 * mod.in_features * mod.out_features * (output.numel() // mod.out_features)
        elif isinstance(mod, nn.ConvTranspose2d):  # each input pixel scatters a full kernel
            k = mod.kernel_size[0] * mod.kernel_size[1]
            per_pixel = 2 * mod.in_channels * mod.out_channels // mod.groups * k
            flops = per_pixel * x.shape[0] * x.shape[-1] * x.shape[-2]
        else:
            k = int(torch.tensor(mod.kernel_size).prod())
            out_pixels = output.numel() // output.shape[1]
            flops = 2 * mod.in_channels // mod.groups * mod.out_channels * k * out_pixels
        self.fwd[label] += flops
        self.bwd[label] += flops * (2 if x.requires_grad else 1)
        if isinstance(mod, nn.Conv2d) and not isinstance(mod, nn.ConvTranspose2d):
            self.convs[label].append(
                (
                    tuple(x.shape),
                    tuple(mod.weight.shape),
                    mod.stride,
                    mod.padding,
                    mod.groups,
                    bool(x.requires_grad),
                    flops,
                )
            )


def random_frame(module: nn.Module, actors: int, device: str, seed: int = 0) -> tuple:
    """One random frame for ``module`` (a PnPModule): ``(lidar (1, C_l, H, W), raster (1, C_m,
    H, W), boxes (actors, 5), batch_idx (actors,), target (actors, T, 2))``. LiDAR occupancy 5 %,
    map 30 %, actors spread over the region 4 m from its edges, targets 0.5 m off each actor:
    the benchmarks' timings do not depend on content."""
    grid = module.input_grid
    g = torch.Generator().manual_seed(seed)
    c_lidar = module.net.backbone.lidar.blocks[0].body[0][0].in_channels
    c_map = module.net.backbone.map.blocks[0].body[0][0].in_channels
    lidar = (torch.rand(1, c_lidar, *grid.shape, generator=g) < 0.05).float().to(device)
    raster = (torch.rand(1, c_map, *grid.shape, generator=g) < 0.3).float().to(device)
    boxes = torch.zeros(actors, 5)
    boxes[:, 0] = grid.x_min + 4 + torch.rand(actors, generator=g) * (grid.x_max - grid.x_min - 8)
    boxes[:, 1] = grid.y_min + 4 + torch.rand(actors, generator=g) * (grid.y_max - grid.y_min - 8)
    boxes[:, 2] = torch.rand(actors, generator=g) * 6.28 - 3.14
    boxes = boxes.to(device)
    batch_idx = torch.zeros(actors, dtype=torch.long, device=device)
    target = boxes[:, None, :2].expand(-1, module.num_steps, -1) + 0.5
    return lidar, raster, boxes, batch_idx, target


def profiled(fn: Callable[[], Any]) -> tuple[Any, Any]:
    """Run ``fn`` under the CPU profiler; returns ``(result, prof)``."""
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        out = fn()
    return out, prof


def _label_of(ev: Any, labels: tuple[str, ...] = LABELS) -> str | None:
    while ev is not None:
        if ev.name in labels:
            return ev.name
        ev = ev.cpu_parent
    return None


def attribute(prof: Any, labels: tuple[str, ...] = LABELS) -> dict[str, dict[str, float]]:
    """Seconds per label, ``{"fwd": {...}, "bwd": {...}}``, from one profiled step.

    Forward: the self time of every op under a label range (innermost label). Backward: every
    top-level ``autograd::engine::evaluate_function`` node's inclusive time, charged to the label
    of the forward op with its sequence number; unlabelled work is ``other``. ``labels``: the
    range names that count as labels (default :data:`LABELS`).
    """
    events = list(prof.events())
    seq_label: dict[int, str] = {}
    fwd: Counter[str] = Counter()
    bwd: Counter[str] = Counter()
    for ev in events:
        if ev.name.startswith("autograd::engine::evaluate_function"):
            continue
        label = _label_of(ev, labels)
        if ev.sequence_nr >= 0 and label is not None:
            # the outermost op with this sequence number decides (events are in start order)
            seq_label.setdefault(ev.sequence_nr, label)
    for ev in events:
        if ev.name.startswith("autograd::engine::evaluate_function"):
            if ev.cpu_parent is None or not ev.cpu_parent.name.startswith("autograd::engine"):
                bwd[seq_label.get(ev.sequence_nr, "other")] += ev.cpu_time_total / 1e6
            continue
        if _is_in_backward(ev):
            continue
        fwd[_label_of(ev, labels) or "other"] += ev.self_cpu_time_total / 1e6
    return {"fwd": dict(fwd), "bwd": dict(bwd)}


def _is_in_backward(ev: Any) -> bool:
    while ev is not None:
        if ev.name.startswith("autograd::engine::evaluate_function"):
            return True
        ev = ev.cpu_parent
    return False


def top_ops(prof: Any, n: int = 12) -> list[dict[str, Any]]:
    """The ``n`` ops with the largest self CPU time: name, seconds, share, calls."""
    rows = sorted(prof.key_averages(), key=lambda r: r.self_cpu_time_total, reverse=True)
    total = sum(r.self_cpu_time_total for r in rows) or 1.0
    return [
        {
            "op": r.key,
            "self_s": r.self_cpu_time_total / 1e6,
            "share": r.self_cpu_time_total / total,
            "calls": r.count,
        }
        for r in rows[:n]
    ]


def conv_microbench(convs: list[tuple]) -> Callable[[], float]:
    """A callable that runs every recorded conv call once, alone (forward + backward, random data,
    the same shapes and input-gradient needs as in the model) and returns its seconds."""
    cases = []
    for xs, ws, stride, pad, groups, need_x, _ in convs:
        x = torch.randn(xs, requires_grad=need_x)
        w = torch.randn(ws, requires_grad=True)
        cases.append((x, w, stride, pad, groups))

    def run() -> float:
        t0 = time.perf_counter()
        for x, w, stride, pad, groups in cases:
            y = F.conv2d(x, w, None, stride, pad, 1, groups)
            y.backward(torch.ones_like(y))
            x.grad = w.grad = None
        return time.perf_counter() - t0

    return run


def conv_flops(convs: list[tuple]) -> float:
    """Forward + backward FLOPs of the recorded conv calls (backward 2x, 1x without input grad)."""
    return float(sum(c[6] * (3 if c[5] else 2) for c in convs))


def interleaved(fns: dict[str, Callable[[], float]], rounds: int) -> dict[str, float]:
    """Median seconds of each callable, run in alternation ``rounds`` times (after one warm-up
    round), so that load on a shared machine affects them alike."""
    runs: dict[str, list[float]] = {k: [] for k in fns}
    for r in range(rounds + 1):
        for k, fn in fns.items():
            t = fn()
            if r:
                runs[k].append(t)
    return {k: statistics.median(v) for k, v in runs.items()}
