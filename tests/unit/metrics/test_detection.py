"""DetectionAP against a brute-force numpy reference and scikit-learn; DDP state reduction."""

from __future__ import annotations

import json
import math
import socket
import subprocess
import sys

import numpy as np
import pytest
import torch
from sklearn.metrics import average_precision_score, precision_recall_curve
from tests.helpers.paths import ROOT
from torchmetrics.utilities import dim_zero_cat

from pedpnp.metrics import DetectionAP, MotionNLL, OccupancyAP

# ----------------------------------------------------------------------------- reference


def _ref_greedy(dets, gts, thr) -> dict[int, int]:
    """dets: [(x, y, score, frame, idx)], gts: [(x, y, frame, idx)] -> {det idx: gt idx}."""
    taken: set[int] = set()
    out = {}
    for x, y, _, f, i in sorted(dets, key=lambda d: (-d[2], d[4])):
        best, best_d = None, math.inf
        for gx, gy, gf, j in gts:
            if gf == f and j not in taken:
                d = math.hypot(x - gx, y - gy)
                if d < thr and d < best_d:
                    best, best_d = j, d
        if best is not None:
            taken.add(best)
            out[i] = best
    return out


def reference_ap(batches, thr) -> float:
    """Brute force: global frame ids, two-stage ignore matching, O(N^2) interpolated PR area."""
    ranked, num_gt = [], 0  # (score, is_tp)
    for b, (pxy, ps, pb, gxy, gb, gign) in enumerate(batches):
        dets = [(pxy[i][0], pxy[i][1], ps[i], (b, pb[i]), i) for i in range(len(ps))]
        gts = [(gxy[j][0], gxy[j][1], (b, gb[j]), j) for j in range(len(gb))]
        real = [g for g in gts if not gign[g[3]]]
        ign = [g for g in gts if gign[g[3]]]
        num_gt += len(real)
        m1 = _ref_greedy(dets, real, thr)
        m2 = _ref_greedy([d for d in dets if d[4] not in m1], ign, thr)
        ranked += [(d[2], d[4] in m1) for d in dets if d[4] not in m2]
    if num_gt == 0:
        return math.nan
    taus = sorted({s for s, _ in ranked}, reverse=True)
    prec, rec = [], []
    for tau in taus:
        tp = sum(1 for s, t in ranked if s >= tau and t)
        fp = sum(1 for s, t in ranked if s >= tau and not t)
        prec.append(tp / (tp + fp))
        rec.append(tp / num_gt)
    ap, prev = 0.0, 0.0
    for i in range(len(taus)):
        ap += (rec[i] - prev) * max(prec[i:])
        prev = rec[i]
    return ap


def random_batch(rng, frames=3, ties=False):
    G = int(rng.integers(0, 12))
    gxy = rng.uniform(0, 8, (G, 2))
    gb = rng.integers(0, frames, G)
    gign = rng.random(G) < 0.2
    hit = rng.random(G) < 0.7
    jitter = rng.normal(0, 0.35, (G, 2))
    n_fp = int(rng.integers(0, 8))
    pxy = np.concatenate([gxy[hit] + jitter[hit], rng.uniform(0, 8, (n_fp, 2))])
    pb = np.concatenate([gb[hit], rng.integers(0, frames, n_fp)])
    ps = rng.random(len(pb))
    if ties:
        ps = ps.round(1)
    return pxy, ps, pb, gxy, gb, gign


def _tensors(batch):
    pxy, ps, pb, gxy, gb, gign = batch
    return (
        torch.tensor(pxy, dtype=torch.float32).reshape(-1, 2),
        torch.tensor(ps, dtype=torch.float32),
        torch.tensor(pb, dtype=torch.long),
        torch.tensor(gxy, dtype=torch.float32).reshape(-1, 2),
        torch.tensor(gb, dtype=torch.long),
        torch.tensor(gign, dtype=torch.bool),
    )


def _lists(batch):
    pxy, ps, pb, gxy, gb, gign = (np.asarray(a) for a in batch)
    ps = ps.astype(np.float32).astype(np.float64)  # what the metric sees
    return (pxy.reshape(-1, 2).tolist(), ps.tolist(), pb.tolist(), gxy.reshape(-1, 2).tolist(),
            gb.tolist(), gign.tolist())  # fmt: skip


# ----------------------------------------------------------------------------- tests


@pytest.mark.parametrize("ties", [False, True])
def test_random_against_brute_force(ties: bool) -> None:
    rng = np.random.default_rng(3 + ties)
    thresholds = (0.3, 0.5, 1.0, 2.0)
    for _ in range(6):
        batches = [random_batch(rng, ties=ties) for _ in range(int(rng.integers(1, 5)))]
        metric = DetectionAP(thresholds=thresholds)
        for b in batches:
            metric.update(*_tensors(b))
        out = metric.compute()
        assert sorted(out) == sorted(f"ap@{t:g}" for t in thresholds)
        for t in thresholds:
            want = reference_ap([_lists(b) for b in batches], t)
            assert out[f"ap@{t:g}"].item() == pytest.approx(want, abs=1e-12)


def test_frames_of_different_batches_are_not_confused() -> None:
    # Batch 1 has a truth in frame 0, batch 2 a detection in frame 0 at the same place.
    metric = DetectionAP()
    metric.update(torch.zeros(0, 2), torch.zeros(0), torch.zeros(0, dtype=torch.long),
                  torch.zeros(1, 2), torch.zeros(1, dtype=torch.long))  # fmt: skip
    metric.update(torch.zeros(1, 2), torch.ones(1), torch.zeros(1, dtype=torch.long),
                  torch.zeros(0, 2), torch.zeros(0, dtype=torch.long))  # fmt: skip
    assert metric.compute()["ap@0.5"].item() == 0.0


def _separated_scene(rng, n_tp, n_fp, n_missed):
    """Truths 10 m apart, one at most per frame: every detection's TP/FP status is by design."""
    n_gt = n_tp + n_missed
    gxy = np.stack([np.arange(n_gt) * 10.0, np.zeros(n_gt)], 1)
    gb = rng.integers(0, 3, n_gt)
    pxy = np.concatenate(
        [gxy[:n_tp] + 0.1, np.stack([np.arange(n_fp) * 10.0 + 5, np.ones(n_fp)], 1)]
    )
    pb = np.concatenate([gb[:n_tp], rng.integers(0, 3, n_fp)])
    flags = np.concatenate([np.ones(n_tp), np.zeros(n_fp)])
    return pxy, pb, gxy, gb, flags


def _run(pxy, ps, pb, gxy, gb, gign=None, thresholds=(0.5,)) -> dict:
    metric = DetectionAP(thresholds=thresholds)
    t = _tensors((pxy, ps, pb, gxy, gb, np.zeros(len(gb), bool) if gign is None else gign))
    metric.update(*t)
    return metric.compute()


def test_against_sklearn_curve_with_recall_ceiling() -> None:
    """Every detection's status is known: AP = ceiling x area under sklearn's curve's envelope."""
    rng = np.random.default_rng(7)
    for _ in range(10):
        n_tp, n_fp, n_missed = (int(v) for v in rng.integers(1, 30, 3))
        pxy, pb, gxy, gb, flags = _separated_scene(rng, n_tp, n_fp, n_missed)
        ps = rng.random(len(flags)).astype(np.float32).astype(np.float64)
        ap = _run(pxy, ps, pb, gxy, gb)["ap@0.5"].item()
        precision, recall, _ = precision_recall_curve(flags, ps)
        p, r = precision[::-1][1:], recall[::-1][1:]  # increasing recall, sklearn's (1, 0) removed
        envelope = np.maximum.accumulate(p[::-1])[::-1]
        want = n_tp / (n_tp + n_missed) * np.sum(np.diff(r, prepend=0.0) * envelope)
        assert ap == pytest.approx(want, abs=1e-12)
        assert ap >= n_tp / (n_tp + n_missed) * average_precision_score(flags, ps) - 1e-12


def test_equals_sklearn_average_precision_when_precision_is_monotone() -> None:
    """FP gaps between successive TPs non-decreasing => precision at TPs is already monotone, so the
    interpolated AP equals sklearn's step-wise AP exactly, times the recall ceiling TP / GT."""
    rng = np.random.default_rng(11)
    for _ in range(10):
        n_tp, n_missed = int(rng.integers(2, 20)), int(rng.integers(0, 10))
        gaps = np.sort(rng.integers(0, 4, n_tp))
        ranking = np.concatenate([np.r_[np.zeros(g), 1.0] for g in gaps])  # best first
        n_fp = int((ranking == 0).sum())
        pxy, pb, gxy, gb, flags = _separated_scene(rng, n_tp, n_fp, n_missed)
        scores = np.sort(rng.random(len(ranking)))[::-1].astype(np.float32).astype(np.float64)
        assert len(np.unique(scores)) == len(scores)
        # Give the k-th best score to the detection of the k-th ranking slot.
        ps = np.empty(len(flags))
        ps[flags == 1] = scores[ranking == 1]
        ps[flags == 0] = scores[ranking == 0]
        ap = _run(pxy, ps, pb, gxy, gb)["ap@0.5"].item()
        want = average_precision_score(flags, ps) * n_tp / (n_tp + n_missed)
        assert ap == pytest.approx(want, abs=1e-12)


def test_perfect_detector_and_high_scoring_false_positive() -> None:
    rng = np.random.default_rng(5)
    n = 7
    pxy, pb, gxy, gb, _ = _separated_scene(rng, n, 0, 0)
    ps = rng.random(n)
    assert _run(pxy, ps, pb, gxy, gb)["ap@0.5"].item() == 1.0
    # One FP above all TPs: precision at the k-th TP is k / (k + 1), its envelope N / (N + 1).
    pxy2 = np.concatenate([pxy, [[1000.0, 1000.0]]])
    ps2, pb2 = np.concatenate([ps, [2.0]]), np.concatenate([pb, [0]])
    ap = _run(pxy2, ps2, pb2, gxy, gb)["ap@0.5"].item()
    assert ap == pytest.approx(n / (n + 1), abs=1e-12)
    # A low-scoring FP below every TP changes nothing.
    ps3 = np.concatenate([ps, [-1.0]])
    assert _run(pxy2, ps3, pb2, gxy, gb)["ap@0.5"].item() == 1.0


def test_no_truth_is_undefined_and_no_detection_gives_zero() -> None:
    """No positive: AP is undefined (NaN, written as null), never 0; positives but no detection:
    0 (the detector found nothing)."""
    no_truth = _run(np.array([[0.0, 0]]), [0.5], [0], np.zeros((0, 2)), np.zeros(0, int))
    assert math.isnan(no_truth["ap@0.5"].item())
    only_ignored = _run(np.array([[0.0, 0]]), [0.5], [0], np.zeros((1, 2)), [0], np.array([True]))
    assert math.isnan(only_ignored["ap@0.5"].item())  # an ignored truth is no positive
    assert (
        _run(np.zeros((0, 2)), [], np.zeros(0, int), np.zeros((2, 2)), [0, 1])["ap@0.5"].item()
        == 0.0
    )
    empty = DetectionAP(thresholds=(0.3, 2)).compute()  # nothing updated
    assert set(empty) == {"ap@0.3", "ap@2"} and all(v.isnan() for v in empty.values())


def test_ignore_mask() -> None:
    gxy = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]])
    gb = np.zeros(3, int)
    # Detections at truths 0 and 2 (truth 1 missed); the one at truth 2 scores highest.
    pxy = np.array([[0.1, 0.0], [20.1, 0.0]])
    ps, pb = [0.5, 0.9], [0, 0]
    assert _run(pxy, ps, pb, gxy, gb)["ap@0.5"].item() == pytest.approx(2 / 3)
    # Ignoring the missed truth removes it from the positives: recall reaches 1.
    ign = np.array([False, True, False])
    assert _run(pxy, ps, pb, gxy, gb, ign)["ap@0.5"].item() == pytest.approx(1.0)
    # Ignoring truth 2: its detection is dropped (not a false positive, which would give 1/2).
    ign = np.array([False, True, True])
    assert _run(pxy, ps, pb, gxy, gb, ign)["ap@0.5"].item() == pytest.approx(1.0)
    # Deleting truth 2 instead makes that detection a false positive above the TP.
    assert _run(pxy, ps, pb, gxy[:2], gb[:2], ign[:2])["ap@0.5"].item() == pytest.approx(0.5)
    # An ignored truth nearer to a detection does not steal it from a real truth.
    gxy2, ign2 = np.array([[0.0, 0.0], [0.15, 0.0]]), np.array([False, True])
    assert _run(pxy[:1], ps[:1], pb[:1], gxy2, [0, 0], ign2)["ap@0.5"].item() == 1.0
    # Each ignored truth absorbs one detection only: a duplicate on it is a false positive.
    pxy3 = np.array([[0.1, 0.0], [20.1, 0.0], [20.0, 0.1]])
    ap = _run(pxy3, [0.5, 0.9, 0.8], [0, 0, 0], gxy, gb, np.array([False, True, True]))
    assert ap["ap@0.5"].item() == pytest.approx(0.5)
    metric = DetectionAP()
    metric.update(*_tensors((pxy, ps, pb, gxy, gb, np.array([False, True, True]))))
    assert metric.num_gt.item() == 1


# ----------------------------------------------------------------------------- DDP


def simulate_reduce(metrics, fresh):
    """Reduce the states of ``metrics`` (one per 'rank') into ``fresh`` like torchmetrics' sync."""
    for name, fx in fresh._reductions.items():
        assert fx is not None, f"state {name} has no dist_reduce_fx"
        vals = [getattr(m, name) for m in metrics]
        if isinstance(vals[0], list):
            setattr(fresh, name, fx([t for v in vals for t in v]))
        else:
            setattr(fresh, name, fx(torch.stack(vals)))
    fresh._update_count = sum(m._update_count for m in metrics)
    return fresh


def test_states_reduce_across_ranks() -> None:
    rng = np.random.default_rng(9)
    batches = [_tensors(random_batch(rng)) for _ in range(6)]
    single, rank0, rank1, merged = (DetectionAP(thresholds=(0.5, 1.0)) for _ in range(4))
    for i, b in enumerate(batches):
        single.update(*b)
        (rank0 if i % 2 else rank1).update(*b)
    want = single.compute()
    assert want["ap@1"] > 0
    got = simulate_reduce([rank0, rank1], DetectionAP(thresholds=(0.5, 1.0))).compute()
    merged.merge_state(rank0)
    merged.merge_state(rank1)
    for k in want:
        assert got[k].item() == pytest.approx(want[k].item(), abs=1e-12)
        assert merged.compute()[k].item() == pytest.approx(want[k].item(), abs=1e-12)
    assert dim_zero_cat(rank0.scores).numel() + dim_zero_cat(rank1.scores).numel() == sum(
        b[1].numel() for b in batches
    )


def _worker():
    from tests.helpers import ddp_worker

    return ddp_worker


def _motion_batch(g: torch.Generator) -> tuple:
    D, T = 6, 3
    pmf = torch.softmax(torch.randn(D, T, 48, generator=g), -1).reshape(D, T, 6, 8)
    gt = torch.tensor([0, 1, -1, 2, -1, 3])
    return (torch.rand(D, generator=g), gt, pmf, torch.randn(D, T, 2, generator=g) * 1.5,
            torch.rand(D, T, generator=g) < 0.8, 5)  # fmt: skip


def _undetected_batch(g: torch.Generator) -> tuple:
    D, M, T = 4, 3, 3
    pmf = torch.softmax(torch.randn(D, T, 48, generator=g), -1).reshape(D, T, 6, 8)
    poses = torch.cat([torch.rand(D, 2, generator=g) * 2, torch.rand(D, 1, generator=g) * 6], 1)
    return (pmf, poses, torch.tensor([0, 0, 1, 1]), torch.rand(M, T, 2, generator=g) * 3 - 1,
            torch.rand(M, T, generator=g) < 0.9, torch.tensor([0, 1, 1]))  # fmt: skip


def test_ddp_gloo_two_ranks_equal_single_process(tmp_path) -> None:
    rng = np.random.default_rng(2)
    g = torch.Generator().manual_seed(0)
    occ = [
        (torch.rand(2, 2, 8, 8, generator=g), torch.rand(2, 2, 8, 8, generator=g) < 0.3)
        for _ in range(2)
    ]
    nll = [(torch.rand(4, 3, generator=g), torch.rand(4, 3, generator=g) < 0.7) for _ in range(2)]
    data = {"det": [_tensors(random_batch(rng)) for _ in range(4)], "occ": occ, "nll": nll}
    data["mar"] = [_motion_batch(g) for _ in range(3)]
    data["und"] = [_undetected_batch(g) for _ in range(2)]
    det, o, m = DetectionAP(thresholds=(0.5, 1.0)), OccupancyAP(2, 100), MotionNLL(3)
    for b in data["det"]:
        det.update(*b)
    for r in range(2):
        o.update(*occ[r])
        m.update(*nll[r])
    want = {k: v.tolist() for k, v in {**det.compute(), **o.compute(), **m.compute()}.items()}
    new = _worker().make_new()
    for r in range(2):
        new["cal_"].update(*occ[r])
        new["und_"].update(*data["und"][r])
    for b in data["mar"]:
        new["mar_"].update(*b)
    for prefix, metric in new.items():
        want.update({prefix + k: v.tolist() for k, v in metric.compute().items()})
    assert want["ap@0.5"] > 0 and want["count"] > 0
    assert want["mar_count"] > 0 and want["und_count"] > 0 and want["cal_ace"] > 0

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    torch.save(data, tmp_path / "data.pt")
    worker = ROOT / "tests" / "helpers" / "ddp_worker.py"
    procs = [
        subprocess.Popen(
            [
                sys.executable,
                str(worker),
                str(r),
                str(port),
                str(tmp_path / "data.pt"),
                str(tmp_path / f"rank{r}.json"),
            ],
        )
        for r in range(2)
    ]
    try:
        codes = [p.wait(timeout=120) for p in procs]
    finally:
        for p in procs:
            p.kill()
    assert codes == [0, 0]
    results = {r: json.loads((tmp_path / f"rank{r}.json").read_text()) for r in range(2)}
    for r in range(2):
        assert results[r].keys() == want.keys()
        for k in want:
            np.testing.assert_allclose(results[r][k], want[k], atol=1e-6, rtol=1e-6, err_msg=k)
