"""PnPMetrics: the one producer of the metrics.json keys, against docs/metrics.md and independent
references (scikit-learn's AP, a hand-computed NLL)."""

from __future__ import annotations

import dataclasses
import math
import re

import numpy as np
import pytest
import torch
from sklearn.metrics import average_precision_score
from tests.helpers.factories import ACTOR, INPUT, T, make_batch, make_module
from tests.helpers.paths import ROOT

from pedpnp.data.types import Batch
from pedpnp.metrics import PnPMetrics
from pedpnp.models.detection import Detections
from pedpnp.models.motion.categorical import CategoricalMotion, HeadOutput
from pedpnp.training.module import metrics_meta

DOC = ROOT / "docs" / "metrics.md"
TOP_M = 5
SCENE = INPUT.scaled(4)  # 8 x 8, the factories' scene grid


def _suite() -> PnPMetrics:
    return PnPMetrics(
        T,
        ACTOR,
        SCENE,
        match_radius=0.5,
        min_points=1,
        ap_thresholds=(0.3, 0.5),
        min_rmse_top_m=TOP_M,
    )


def _output(batch: Batch, det: Detections, seed: int = 0) -> HeadOutput:
    """Random forecasts for ``det`` and random scene / P_agg maps in (0, 1)."""
    g = _gen(seed)
    logits = torch.randn(det.boxes.shape[0], T, *ACTOR.shape, generator=g)
    shape = batch.occupancy.shape
    scene = torch.rand(shape, generator=g)
    return HeadOutput(CategoricalMotion(logits, ACTOR), scene, torch.rand(shape, generator=g))


def _batch() -> Batch:
    """The factories' batch with its futures moved off the cell edges (they sit on them: straight
    0.5 m steps along the heading), so that rounding cannot pick a neighbouring cell."""
    batch = make_batch(seed=3)
    shift = torch.tensor([0.11, -0.07]) + 0.05 * torch.rand(
        *batch.gt_future.shape, generator=_gen()
    )
    return dataclasses.replace(batch, gt_future=batch.gt_future + shift)


def _gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _perfect(batch: Batch) -> Detections:
    """One detection on every truth, distinct scores in (0.5, 1)."""
    n = batch.gt_boxes.shape[0]
    return Detections(batch.gt_boxes.clone(), torch.linspace(0.95, 0.55, n), batch.batch_idx)


def _scored(det: Detections | None = None) -> tuple[dict[str, float], Batch, HeadOutput]:
    batch = _batch()
    det = _perfect(batch) if det is None else det
    out = _output(batch, det)
    suite = _suite()
    suite.update(batch, det, det, out)
    scalars, _ = suite.compute(0.05, op_found=True, motion_at_op=True)
    return scalars, batch, out


def _pattern(key: str) -> str:
    """A produced key as docs/metrics.md spells it: ``{t}`` steps, ``{d}`` distances, ``{M}``."""
    key = re.sub(r"_step\d+$", "_step{t}", key)
    key = re.sub(r"^det_ap_\d+(\.\d+)?$", "det_ap_{d}", key)
    return key.replace(f"min_rmse_{TOP_M}", "min_rmse_{M}")


def _table_keys(heading: str) -> list[str]:
    """The backquoted keys in the first column of the table under ``heading`` in docs/metrics.md."""
    lines = DOC.read_text().splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(heading))
    keys = []
    for line in lines[start + 1 :]:
        if not line.strip():
            if keys:
                break
            continue
        if not line.startswith("|"):
            break
        first = line.split("|")[1]
        keys += re.findall(r"`([^`]+)`", first)
    return keys


def test_the_keys_are_exactly_the_documented_ones():
    scalars, _, _ = _scored()
    produced = {_pattern(k) for k in scalars}
    documented = _table_keys("Scalars")
    assert len(documented) == len(set(documented)), "a key is listed twice in docs/metrics.md"
    assert produced - set(documented) == set(), "produced but not in docs/metrics.md"
    assert set(documented) - produced == set(), "in docs/metrics.md but not produced"
    # every step and distance is there, once
    assert {k for k in scalars if k.startswith("scene_ap_step")} == {
        "scene_ap_step1",
        "scene_ap_step2",
    }
    assert {k for k in scalars if k.startswith("det_ap_")} == {"det_ap_0.3", "det_ap_0.5"}


def test_the_meta_fields_are_documented():
    meta = {"schema", *metrics_meta(make_module(), "x.ckpt", None, num_frames=2)}
    assert meta == set(_table_keys("Meta fields"))


def test_perfect_detections_score_ap_1_and_full_recall():
    scalars, batch, _ = _scored()
    assert scalars["det_ap_0.3"] == 1.0 and scalars["det_ap_0.5"] == 1.0
    assert scalars["op_recall"] == 1.0 and scalars["op_precision"] == 1.0
    assert scalars["op_detections_per_frame"] == pytest.approx(batch.gt_boxes.shape[0] / 2)
    assert scalars["op_threshold"] == 0.05 and scalars["op_found"] == 1.0
    assert scalars["det_max_recall"] == 1.0
    assert scalars["motion_count"] == batch.gt_boxes.shape[0]
    # nothing missed: no pair behind the undetected and missed-coverage means
    assert scalars["undetected_count"] == 0.0 and scalars["missed_pedestrians"] == 0.0
    assert math.isnan(scalars["undetected_occupancy"]) and math.isnan(scalars["missed_scene_prob"])


def test_scene_ap_matches_sklearn_on_the_same_pixels():
    scalars, batch, out = _scored()
    occ = batch.occupancy
    assert scalars["scene_base_rate"] == pytest.approx(float(occ.float().mean()))
    aps = []
    for t in range(T):
        y, p = occ[:, t].reshape(-1).numpy(), out.scene[:, t].reshape(-1).double().numpy()
        aps.append(average_precision_score(y, p))
        assert scalars[f"scene_ap_step{t + 1}"] == pytest.approx(aps[-1], abs=1e-3)
    assert scalars["scene_avg_map"] == pytest.approx(float(np.mean(aps)), abs=1e-3)
    assert scalars["scene_final_map"] == scalars[f"scene_ap_step{T}"]


def test_motion_nll_is_the_mean_log_probability_of_the_truth_cell():
    scalars, batch, out = _scored()
    boxes, future = batch.gt_boxes.double(), batch.gt_future.double()
    c, s = torch.cos(boxes[:, 2])[:, None], torch.sin(boxes[:, 2])[:, None]
    d = future - boxes[:, None, :2]
    local = torch.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)
    assert bool(ACTOR.contains(local).all())  # every truth on the grid: every pair counts
    rc = ACTOR.pixel_index(local)
    logp = torch.log_softmax(out.motion.logits.reshape(*local.shape[:2], -1).double(), -1)
    flat = rc[..., 0] * ACTOR.shape[1] + rc[..., 1]
    nll = -logp.gather(2, flat[..., None].long())[..., 0]  # (N, T)
    for t in range(T):
        assert scalars[f"motion_nll_step{t + 1}"] == pytest.approx(
            float(nll[:, t].mean()), rel=1e-5
        )
    assert scalars["motion_nll"] == pytest.approx(float(nll.mean()), rel=1e-5)
    assert scalars["motion_nll_all_tp"] == pytest.approx(float(nll.mean()), rel=1e-5)


def test_a_missed_pedestrian_is_counted_once():
    batch = _batch()
    full = _perfect(batch)
    keep = torch.arange(full.scores.shape[0]) != 0
    scalars, _, _ = _scored(Detections(full.boxes[keep], full.scores[keep], full.batch_idx[keep]))
    assert scalars["undetected_count"] == 1.0 and scalars["missed_pedestrians"] == 1.0
    assert scalars["missed_pairs"] == T
    assert scalars["op_recall"] == pytest.approx(0.8) and scalars["motion_count"] == 4.0


def test_an_off_grid_truth_is_counted_and_scored_on_its_border_cell():
    batch = _batch()
    box = batch.gt_boxes[0].double()
    c, s = torch.cos(box[2]), torch.sin(box[2])
    local = torch.tensor([30.0, 0.9], dtype=torch.float64)  # far ahead of actor 0, at step T
    world = box[:2] + torch.stack([c * local[0] - s * local[1], s * local[0] + c * local[1]])
    future = batch.gt_future.clone()
    future[0, -1] = world.float()
    batch = dataclasses.replace(batch, gt_future=future)
    det = _perfect(batch)
    out = _output(batch, det)
    suite = _suite()
    suite.update(batch, det, det, out)
    scalars, _ = suite.compute(0.05, op_found=True, motion_at_op=True)
    n = batch.gt_boxes.shape[0]
    assert scalars["motion_outside"] == 1 and scalars["motion_outside_final"] == 1
    assert scalars["motion_outside_step1"] == 0 and scalars["motion_pairs_outside"] == 1
    assert scalars["motion_pairs"] == n * T and scalars["motion_count_final"] == n
    assert scalars["motion_outside_all_tp"] == 1 and scalars["motion_pairs_outside_all_tp"] == 1
    # the border cell ahead: (30, 0.9) scaled onto x = 1.75 is (1.75, 0.0525): row 4, col 7
    logp = torch.log_softmax(out.motion.logits[0, -1].reshape(-1).double(), -1)
    border = -float(logp[4 * ACTOR.shape[1] + 7])
    others, _ = scalars_without_actor_0(batch, det, out)
    want = (border + others["motion_nll_final"] * (n - 1)) / n
    assert scalars["motion_nll_final"] == pytest.approx(want, rel=1e-5)
    assert scalars["motion_nll_all_tp"] == pytest.approx(scalars["motion_nll"], rel=1e-6)
    # the expected distance of actor 0 is to the true point, 30 m away: it dominates the mean
    assert scalars["motion_expected_rmse_final"] > 25.0 / n


def scalars_without_actor_0(batch: Batch, det: Detections, out: HeadOutput):
    """The same suite on actors 1.. only (their detections and forecasts)."""
    keep = torch.arange(batch.gt_boxes.shape[0]) != 0
    sub = dataclasses.replace(
        batch,
        gt_boxes=batch.gt_boxes[keep],
        gt_future=batch.gt_future[keep],
        gt_future_valid=batch.gt_future_valid[keep],
        gt_num_points=batch.gt_num_points[keep],
        batch_idx=batch.batch_idx[keep],
    )
    sub_det = Detections(det.boxes[keep], det.scores[keep], det.batch_idx[keep])
    sub_out = HeadOutput(CategoricalMotion(out.motion.logits[keep], ACTOR), out.scene, out.p_agg)
    suite = _suite()
    suite.update(sub, sub_det, sub_det, sub_out)
    return suite.compute(0.05, op_found=True, motion_at_op=True)


def _cv_batch() -> tuple[Batch, Detections]:
    """Exact constant-velocity futures (0.5 m per 0.5 s step along the heading) and detections
    placed so that each truth sits at the cell centre (0.25, 0.25) of its detection's frame: every
    extrapolated position is then a cell centre."""
    batch = make_batch(seed=3)
    boxes = batch.gt_boxes
    c, s = torch.cos(boxes[:, 2]), torch.sin(boxes[:, 2])
    shift = torch.stack([0.25 * c - 0.25 * s, 0.25 * s + 0.25 * c], -1)  # R(heading) (0.25, 0.25)
    det_boxes = boxes.clone()
    det_boxes[:, :2] -= shift
    n = boxes.shape[0]
    det = Detections(det_boxes, torch.linspace(0.95, 0.55, n), batch.batch_idx)
    velocity = torch.stack([c, s], -1)  # m/s: the factories' 0.5 m steps of 0.5 s
    return dataclasses.replace(batch, gt_velocity=velocity), det


def test_reference_cv_is_exact_on_constant_velocity_futures():
    batch, det = _cv_batch()
    sigma = torch.tensor([0.3, 0.4], dtype=torch.float64)
    suite = _suite()
    suite.set_reference(sigma, 0.5)
    suite.update(batch, det, det, _output(batch, det))
    v, _ = suite.compute(0.05, op_found=True, motion_at_op=True)
    n = batch.gt_boxes.shape[0]
    assert v["reference_cv_count"] == v["motion_count"] == n
    assert v["reference_cv_pairs"] == v["motion_pairs"] == n * T
    assert v["reference_cv_excluded"] == 0
    assert v["reference_cv_argmax_rmse"] == pytest.approx(0.0, abs=1e-5)
    # the discretised Gaussian's mass of the cell centred on its mean: (2 Phi(res / 2 sigma) - 1)^2
    half = 0.5 * ACTOR.resolution
    for t in range(T):
        one_d = math.erf(half / (float(sigma[t]) * math.sqrt(2)))
        want = -2 * math.log(one_d)
        assert v[f"reference_cv_nll_step{t + 1}"] == pytest.approx(want, abs=0.02)
    assert v["reference_cv_nll_final"] == v[f"reference_cv_nll_step{T}"]


def test_reference_cv_excludes_actors_without_a_velocity_and_is_nan_without_sigma():
    batch, det = _cv_batch()
    vel = batch.gt_velocity.clone()
    vel[0] = float("nan")
    batch = dataclasses.replace(batch, gt_velocity=vel)
    suite = _suite()
    suite.set_reference(torch.tensor([0.3, 0.4]), 0.5)
    suite.update(batch, det, det, _output(batch, det))
    v, _ = suite.compute(0.05, op_found=True, motion_at_op=True)
    n = batch.gt_boxes.shape[0]
    assert v["reference_cv_excluded"] == 1 and v["reference_cv_count"] == n - 1
    assert v["reference_cv_pairs"] == (n - 1) * T and math.isfinite(v["reference_cv_nll"])
    none = _suite()  # no sigma: the keys exist, NaN, zero counts
    none.update(batch, det, det, _output(batch, det))
    w, _ = none.compute(0.05, op_found=True, motion_at_op=True)
    assert math.isnan(w["reference_cv_nll"]) and w["reference_cv_pairs"] == 0


def _without_first(batch: Batch) -> Detections:
    """Perfect detections but the one of truth 0: truth 0 is missed."""
    full = _perfect(batch)
    keep = torch.arange(full.scores.shape[0]) != 0
    return Detections(full.boxes[keep], full.scores[keep], full.batch_idx[keep])


def _run(suite: PnPMetrics, batch: Batch, det: Detections, out: HeadOutput) -> dict[str, float]:
    suite.update(batch, det, det, out)
    return suite.compute(0.05, op_found=True, motion_at_op=True)[0]


def test_max_recall_counts_occupied_cells_at_the_stated_probability():
    batch = _batch()
    det = _perfect(batch)
    occ = batch.occupancy.bool()
    floor = torch.full(occ.shape, 1e-4)
    agg = floor.clone()
    agg[:, 0][occ[:, 0]] = 0.5  # every occupied cell at step 1, none at step 2
    out = HeadOutput(_output(batch, det).motion, floor, agg)
    v = _run(_suite(), batch, det, out)
    assert v["scene_max_recall"] == 0.0  # the 1e-4 floor is no recall
    assert v["agg_max_recall"] == pytest.approx(0.5)  # (1 + 0) / 2 steps
    low = PnPMetrics(T, ACTOR, SCENE, match_radius=0.5, min_points=1, max_recall_min_prob=5e-5)
    assert _run(low, batch, det, out)["scene_max_recall"] == 1.0  # the floor counts at 5e-5


def test_missed_ap_and_ring_control_are_the_metrics_on_the_missed_truths():
    from pedpnp.metrics import MissedOccupancyAP, MissedRingControl

    batch = _batch()
    det = _without_first(batch)
    out = _output(batch, det)
    suite = PnPMetrics(T, ACTOR, SCENE, match_radius=0.5, min_points=1, occupancy_radius=1.7)
    v = _run(suite, batch, det, out)
    missed = (batch.gt_future[:1], batch.gt_future_valid[:1], batch.batch_idx[:1])
    for name, probs in (("scene", out.scene), ("agg", out.p_agg)):
        ap = MissedOccupancyAP(T, SCENE, 1.7, 10000)
        ap.update(probs, batch.occupancy, *missed)
        want = ap.compute()
        assert want["num_pos"].sum() > 0 and want["num_neg"].sum() > 0
        for t in range(T):
            assert v[f"missed_{name}_ap_step{t + 1}"] == pytest.approx(
                float(want["ap_per_step"][t])
            )
        assert v[f"missed_{name}_ap"] == pytest.approx(float(want["avg_map"]))
        assert v[f"missed_{name}_ap_final"] == v[f"missed_{name}_ap_step{T}"]
        ring = MissedRingControl(T, SCENE)
        ring.update(probs, batch.occupancy, *missed, det.boxes[:, :2], det.batch_idx)
        r = ring.compute()
        assert v[f"missed_{name}_prob_unoccupied"] == pytest.approx(float(r["mean_prob"]))
        assert v[f"missed_{name}_prob_unoccupied_step1"] == pytest.approx(
            float(r["mean_prob_per_step"][0])
        )
    assert v["missed_pairs_unoccupied"] == float(r["count"]) > 0
    assert v["missed_ap_base_rate"] == pytest.approx(
        float(want["num_pos"].sum() / (want["num_pos"].sum() + want["num_neg"].sum()))
    )
    # the radius reaches the rasteriser: 1.7 m discs hold more cells than the 0.3 m default
    default = _run(_suite(), batch, det, out)
    assert v["missed_ap_base_rate"] > default["missed_ap_base_rate"] > 0


def test_a_shifted_scene_map_raises_the_missed_mean_and_its_control_alike():
    batch = _batch()
    det = _without_first(batch)
    base = _output(batch, det)
    scene = base.scene * 0.8
    values = [
        _run(_suite(), batch, det, HeadOutput(base.motion, scene + shift, base.p_agg))
        for shift in (0.0, 0.1)
    ]
    for key in ("missed_scene_prob", "missed_scene_prob_unoccupied"):
        assert values[1][key] - values[0][key] == pytest.approx(0.1, abs=1e-6), key
    assert values[1]["missed_agg_prob_unoccupied"] == values[0]["missed_agg_prob_unoccupied"]


def test_nothing_missed_leaves_the_missed_ap_and_control_undefined():
    v, _, _ = _scored()  # perfect detections
    for key in ("missed_scene_ap", "missed_agg_ap_final", "missed_scene_prob_unoccupied"):
        assert math.isnan(v[key]), key
    assert v["missed_pairs_unoccupied"] == 0.0 and v["missed_ap_base_rate"] == 0.0


def test_from_config_reads_the_new_keys_and_defaults_without_them():
    from pedpnp.training.module import METRIC_DEFAULTS

    cfg = dict(METRIC_DEFAULTS, max_recall_min_prob=0.2, occupancy_radius=0.7)
    suite = PnPMetrics.from_config(cfg, T, ACTOR, SCENE, match_radius=0.5, min_points=1)
    assert suite["scene"].min_prob == 0.2 and suite["agg"].min_prob == 0.2
    assert suite["missed_scene_ap"].radius == 0.7 and suite["missed_agg_ap"].radius == 0.7
    old = {k: v for k, v in cfg.items() if k not in ("max_recall_min_prob", "occupancy_radius")}
    old["occupancy_radius"] = None  # a checkpoint's hparams before the keys existed
    legacy = PnPMetrics.from_config(old, T, ACTOR, SCENE, match_radius=0.5, min_points=1)
    assert legacy["scene"].min_prob == 0.01 and legacy["missed_scene_ap"].radius == 0.3
