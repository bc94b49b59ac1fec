"""``python -m pedpnp.cli.evidence ckpt=<checkpoint>``: does the detector's evidence below the
operating point find the pedestrians the cut drops?

An information check, evaluation only. For every frame the network's ``P_agg`` (its actor
forecasts aggregated on the scene grid) is fused with what the cut removed, the detector's cell
probabilities below the operating threshold spread per future step by how far a pedestrian walks
by then (:mod:`pedpnp.models.evidence`). A grid of spreading speeds and weights is scored on the
validation split; the one with the best missed-pedestrian AP is scored once on the test split,
beside ``P_agg`` alone, the network's own scene output, and a control: the same evidence shifted
by ``evidence.shift_m`` metres (same values, wrong places), which a gain that is only extra mass
also shows. Every test difference carries a paired 95 % interval from ``bootstrap.replicates``
resamples of the test scenes (seed ``bootstrap.seed``, the draws ``pedpnp.evaluate`` makes).

If no weight helps, no scene node reading this detector can beat ``P_agg`` by recovering the
missed pedestrians: the information is not in the scores. Writes ``evidence.json`` (every number)
and ``evidence.md`` (the table) into ``out_dir``. Endpoints (docs/metrics.md): ``missed_ap`` is
``missed_scene_ap_avg``'s metric (:class:`~pedpnp.metrics.missed.MissedOccupancyAP`), ``avg_map``
the scene Avg. mAP (:class:`~pedpnp.metrics.occupancy.OccupancyAP`), both averaged over steps.
"""

from __future__ import annotations

import json
import logging
import math
import sys
from pathlib import Path
from typing import Any

import hydra
import numpy as np
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig
from torch import Tensor, nn
from tqdm.auto import tqdm

from pedpnp.cli.evaluate import (
    EvaluateConfigError,
    load_for_evaluation,
    quote_ckpt_arg,
    run_checkpoint_command,
)
from pedpnp.core.io import atomic_write_text
from pedpnp.core.paths import CONF_DIR
from pedpnp.metrics.bootstrap import SceneStates
from pedpnp.metrics.missed import MissedOccupancyAP
from pedpnp.metrics.occupancy import OccupancyAP
from pedpnp.metrics.suite import missed_truths
from pedpnp.models.evidence import fuse, step_radii, subthreshold_evidence
from pedpnp.training.module import PnPModule

log = logging.getLogger(__name__)

#: the endpoints, in table order
ENDPOINTS = ("missed_ap", "avg_map")


def variant_name(kind: str, speed: float, weight: float) -> str:
    """``fused@s1.4,w2`` / ``shifted@...``: one fused map of the grid."""
    return f"{kind}@s{speed:g},w{weight:g}"


class EvidenceMetrics(nn.Module):
    """Scene Avg. mAP and missed-pedestrian AP for each named map (sum states: the scene
    bootstrap merges them)."""

    def __init__(self, names: list[str], num_steps: int, grid: Any, radius: float, bins: int):
        super().__init__()
        self.names = list(names)
        self.key = {n: f"m{i}" for i, n in enumerate(self.names)}  # module names take no "."
        self.ap = nn.ModuleDict({self.key[n]: OccupancyAP(num_steps, bins) for n in self.names})
        self.missed = nn.ModuleDict(
            {self.key[n]: MissedOccupancyAP(num_steps, grid, radius, bins) for n in self.names}
        )

    def update(self, maps: dict[str, Tensor], occupancy: Tensor, missed: tuple) -> None:
        for name in self.names:
            self.ap[self.key[name]].update(maps[name], occupancy)
            self.missed[self.key[name]].update(maps[name], occupancy, *missed)

    def compute(self, names: list[str] | None = None) -> dict[str, float]:
        out: dict[str, float] = {}
        for name in names or self.names:
            out[f"{name}/avg_map"] = float(self.ap[self.key[name]].compute()["avg_map"])
            out[f"{name}/missed_ap"] = float(self.missed[self.key[name]].compute()["avg_map"])
        return out


def _maps(
    module: PnPModule,
    batch: Any,
    speeds: list[float],
    weights: list[float],
    shift: int,
    dt: float,
) -> tuple[dict[str, Tensor], Tensor, tuple]:
    """Every map of one batch (``P_agg``, the scene output, each fused and shifted variant, all
    ``(B, T, Hs, Ws)``), the occupancy target and the missed truths' ``(future, valid, frame)``."""
    net = module.net
    pred = net.predict(batch)
    agg = pred.output.p_agg.clamp(0.0, 1.0).float()
    maps = {"agg": agg, "scene": pred.output.scene.clamp(0.0, 1.0).float()}
    grid, steps = net.scene_grid, agg.shape[1]
    tau = net.operating_threshold()
    for s in speeds:
        ev = subthreshold_evidence(pred.logits, tau, step_radii(s, steps, dt, grid.resolution))
        moved = ev.roll(shift, dims=-1)
        for w in weights:
            maps[variant_name("fused", s, w)] = fuse(agg, ev, w)
            maps[variant_name("shifted", s, w)] = fuse(agg, moved, w)
    missed = missed_truths(pred.detections, batch, module.match_radius)
    return (
        maps,
        batch.occupancy,
        (batch.gt_future[missed], batch.gt_future_valid[missed], batch.batch_idx[missed]),
    )


def _pass(
    module: PnPModule,
    datamodule: Any,
    split: str,
    metrics: EvidenceMetrics,
    knobs: tuple[list[float], list[float], int, float],
    boot: EvidenceMetrics | None = None,
    progress: bool = True,
) -> SceneStates | None:
    """One pass over ``split`` with the grid ``knobs`` (speeds, weights, shift in cells, dt): every
    map into ``metrics``; with ``boot`` (a few of the maps),
    those into it too, recorded per scene for the bootstrap (returned). Keeping the bootstrap's
    states to the maps it needs keeps its memory and time small (each map holds two ``(T, bins)``
    histograms per scene)."""
    loader = getattr(datamodule, f"{split}_dataloader")()
    scenes = datamodule.eval_batches[split].batch_scenes
    states = SceneStates(boot) if boot is not None else None
    with torch.no_grad():
        for i, batch in enumerate(tqdm(loader, desc=f"evidence {split}", disable=not progress)):
            maps, occupancy, missed = _maps(module, batch, *knobs)
            metrics.update(maps, occupancy, missed)
            if states is not None:
                boot.update(maps, occupancy, missed)
                states.record(scenes[i])
    return states


def _interval(x: np.ndarray) -> dict[str, float]:
    lo, hi = np.nanpercentile(x, [2.5, 97.5])
    return {"mean": float(np.nanmean(x)), "sd": float(np.nanstd(x, ddof=1)), "lo": float(lo),
            "hi": float(hi)}  # fmt: skip


def check_evidence_config(node: Any) -> tuple[list[float], list[float], float]:
    """``(speeds, weights, shift_m)`` from ``cfg.evidence``; :class:`EvaluateConfigError` names
    the bad key."""
    speeds = [float(x) for x in node.speeds]
    weights = [float(x) for x in node.weights]
    if not speeds or any(not math.isfinite(s) or s < 0 for s in speeds):
        raise EvaluateConfigError(f"evidence.speeds = {speeds}: allowed: a list of m/s >= 0")
    if not weights or any(not math.isfinite(w) or w <= 0 for w in weights):
        raise EvaluateConfigError(f"evidence.weights = {weights}: allowed: a list of values > 0")
    shift = float(node.shift_m)
    if not math.isfinite(shift) or shift <= 0:
        raise EvaluateConfigError(f"evidence.shift_m = {shift}: allowed: metres > 0")
    return speeds, weights, shift


def run_evidence(cfg: DictConfig) -> dict[str, Any]:
    """The check for ``cfg.ckpt``; returns what ``evidence.json`` holds."""
    speeds, weights, shift_m = check_evidence_config(cfg.evidence)
    out_dir = Path(cfg.out_dir) if cfg.out_dir else Path(HydraConfig.get().runtime.output_dir)
    module, datamodule, ckpt_path, _ = load_for_evaluation(cfg)
    if module.op_threshold.isnan():
        raise EvaluateConfigError(
            f"{ckpt_path} holds no operating point (op_threshold NaN): nothing is below a cut; "
            "allowed: a checkpoint whose training validated with detection.operating_point=recall"
        )
    module.eval()
    torch.manual_seed(int(module.seed))
    datamodule.setup("test")
    grid = module.net.scene_grid
    shift = max(1, round(shift_m / grid.resolution))
    names = ["agg", "scene"] + [
        variant_name(k, s, w) for k in ("fused", "shifted") for s in speeds for w in weights
    ]
    steps = module.metrics["test"].num_steps
    radius = float(module.metric_cfg.get("occupancy_radius") or 0.3)
    bins = int(module.metric_cfg["ap_bins"])
    progress = bool(cfg.trainer.get("enable_progress_bar", True))
    knobs = (speeds, weights, shift, float(datamodule.spec.dt))

    val = EvidenceMetrics(names, steps, grid, radius, bins)
    _pass(module, datamodule, "val", val, knobs, progress=progress)
    val_values = val.compute()
    best = {
        e: max(
            ((s, w) for s in speeds for w in weights),
            key=lambda sw, e=e: val_values[f"{variant_name('fused', *sw)}/{e}"],
        )
        for e in ENDPOINTS
    }
    chosen = {"agg": "agg", "scene": "scene"}
    for e in ENDPOINTS:
        chosen[f"fused_by_{e}"] = variant_name("fused", *best[e])
        chosen[f"shifted_by_{e}"] = variant_name("shifted", *best[e])
    test = EvidenceMetrics(names, steps, grid, radius, bins)
    boot = EvidenceMetrics(sorted(set(chosen.values())), steps, grid, radius, bins)
    states = _pass(module, datamodule, "test", test, knobs, boot, progress)
    assert states is not None
    test_values = test.compute()

    keys = sorted({f"{chosen[k]}/{e}" for k in chosen for e in ENDPOINTS})
    draws = states.replicates(
        boot.compute,
        keys,
        int(cfg.bootstrap.replicates),
        int(cfg.bootstrap.seed),
        progress=progress,
    )
    col = {k: draws[:, i] for i, k in enumerate(keys)}
    differences = {
        f"{k}-agg/{e}": _interval(col[f"{chosen[k]}/{e}"] - col[f"agg/{e}"])
        for k in chosen
        if k != "agg"
        for e in ENDPOINTS
    }
    result = {
        "checkpoint": str(cfg.ckpt),
        "op_threshold": float(module.op_threshold),
        "speeds_m_s": speeds,
        "weights": weights,
        "shift_m": shift * grid.resolution,
        "selected_on_val": {e: {"speed_m_s": s, "weight": w} for e, (s, w) in best.items()},
        "maps": chosen,
        "val": val_values,
        "test": {k: {e: test_values[f"{chosen[k]}/{e}"] for e in ENDPOINTS} for k in chosen},
        "test_grid": test_values,
        "test_differences": differences,
        "bootstrap": {
            "replicates": int(cfg.bootstrap.replicates),
            "seed": int(cfg.bootstrap.seed),
            "scenes": len(states.scene_ids),
        },
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out_dir / "evidence.json", json.dumps(result, indent=1) + "\n")
    atomic_write_text(out_dir / "evidence.md", evidence_table(result))
    log.info("wrote %s and evidence.md", out_dir / "evidence.json")
    for line in evidence_table(result).splitlines():
        log.info("%s", line)
    return result


def evidence_table(result: dict[str, Any]) -> str:
    """``evidence.md``: the test endpoints of each map (percent) and their paired differences
    from ``P_agg`` with 95 % bootstrap intervals."""
    sel = result["selected_on_val"]
    rows = [
        "| map | missed-pedestrian AP (%) | Δ vs P_agg [95 % CI] | Avg. mAP (%) | Δ vs P_agg "
        "[95 % CI] |",
        "|---|---|---|---|---|",
    ]
    labels = {"agg": "P_agg"}
    for e, name in (("missed_ap", "missed-pedestrian AP"), ("avg_map", "Avg. mAP")):
        s, w = sel[e]["speed_m_s"], sel[e]["weight"]
        labels[f"fused_by_{e}"] = (
            f"P_agg + evidence below the cut, best val {name} (speed {s:g} m/s, weight {w:g})"
        )
        labels[f"shifted_by_{e}"] = f"control: the same, evidence shifted {result['shift_m']:g} m"
    labels["scene"] = "the network's scene output"
    for key, label in labels.items():
        cells = [label]
        for e in ENDPOINTS:
            cells.append(f"{100 * result['test'][key][e]:.2f}")
            if key == "agg":
                cells.append("—")
            else:
                d = result["test_differences"][f"{key}-agg/{e}"]
                cells.append(f"{100 * d['mean']:+.2f} [{100 * d['lo']:+.2f}, {100 * d['hi']:+.2f}]")
        rows.append("| " + " | ".join(cells) + " |")
    b = result["bootstrap"]
    rows += [
        "",
        f"Test split, {b['scenes']} scenes; intervals: {b['replicates']} paired resamples of the "
        f"scenes (seed {b['seed']}). Speed and weight chosen on validation; operating threshold "
        f"{result['op_threshold']:.4f}. Checkpoint {result['checkpoint']}.",
    ]
    return "\n".join(rows) + "\n"


@hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name="evidence")
def _main(cfg: DictConfig) -> None:
    """Exit statuses as ``pedpnp.evaluate``'s: 2 a config error, 4 a bad file, 128 + signal."""
    out = cfg.out_dir or HydraConfig.get().runtime.output_dir
    run_checkpoint_command(
        cfg, run_evidence, "the evidence check", f"nothing new was written into {out}"
    )


def main() -> None:
    """Entry point (``ckpt=<path>`` quoted as for ``pedpnp.evaluate``)."""
    sys.argv = [sys.argv[0], *quote_ckpt_arg(sys.argv[1:])]
    _main()


if __name__ == "__main__":
    main()
