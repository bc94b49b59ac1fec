"""The scene bootstrap: recorded per-scene states, merged, against a metric fed the resampled
scenes' batches directly (the brute-force reference)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn
from torchmetrics import MaxMetric, MeanMetric

from pedpnp.metrics import OccupancyAP
from pedpnp.metrics.bootstrap import SceneStates, resample_counts
from pedpnp.metrics.detection import DetectionAP

T = 3


def _suite() -> nn.ModuleDict:
    """Sum states (histograms, a weighted mean) and cat states (detection scores)."""
    return nn.ModuleDict(
        {
            "occ": OccupancyAP(T, 64),
            "det": DetectionAP(thresholds=(0.5, 2.0)),
            "mean": MeanMetric(),
        }
    )


def _batch(seed: int) -> dict[str, torch.Tensor]:
    """One scene's batch: a 2-frame occupancy forecast and detections against truths."""
    g = torch.Generator().manual_seed(seed)
    target = torch.rand(2, T, 8, 8, generator=g) < 0.2
    probs = (torch.rand(2, T, 8, 8, generator=g) + 0.5 * target).clamp(0, 1)
    n_gt, n_det = 3 + seed % 3, 4 + seed % 4
    return {
        "probs": probs,
        "target": target,
        "gt": torch.rand(n_gt, 2, generator=g) * 10,
        "gt_b": torch.randint(0, 2, (n_gt,), generator=g),
        "det": torch.rand(n_det, 2, generator=g) * 10,
        "det_b": torch.randint(0, 2, (n_det,), generator=g),
        "score": torch.rand(n_det, generator=g),
    }


def _feed(suite: nn.ModuleDict, b: dict[str, torch.Tensor]) -> None:
    suite["occ"].update(b["probs"], b["target"])
    suite["det"].update(b["det"], b["score"], b["det_b"], b["gt"], b["gt_b"])
    suite["mean"].update(b["probs"].mean(), weight=b["probs"].numel())


def _values(suite: nn.ModuleDict) -> dict[str, float]:
    out = {f"det_{k}": float(v) for k, v in suite["det"].compute().items()}
    occ = suite["occ"].compute()
    out |= {"avg_map": float(occ["avg_map"]), "max_recall": float(occ["max_recall"])}
    out["mean"] = float(suite["mean"].compute())
    return out


def _recorded(scene_batches: dict[int, list[dict]]) -> tuple[nn.ModuleDict, SceneStates]:
    suite = _suite()
    states = SceneStates(suite)
    for scene, batches in scene_batches.items():
        for b in batches:
            _feed(suite, b)
            states.record(scene)
    return suite, states


SCENES = {s: [_batch(10 * s + i) for i in range(1 + s % 2)] for s in range(5)}


def test_resample_counts_are_a_fixed_multiset_draw() -> None:
    c = resample_counts(7, 50, seed=3)
    assert c.shape == (50, 7) and (c.sum(1) == 7).all() and c.min() >= 0
    np.testing.assert_array_equal(c, resample_counts(7, 50, seed=3))
    assert not np.array_equal(c, resample_counts(7, 50, seed=4))
    with pytest.raises(ValueError, match="scenes and replicates"):
        resample_counts(0, 5, 0)


def test_all_ones_is_the_recorded_pass() -> None:
    suite, states = _recorded(SCENES)
    full = _values(suite)
    states.load(np.ones(5, dtype=np.int64))
    assert _values(suite) == pytest.approx(full, rel=1e-12, nan_ok=True)
    assert states.scene_ids == [0, 1, 2, 3, 4]


@pytest.mark.parametrize("counts", [[2, 0, 1, 0, 2], [0, 0, 5, 0, 0], [1, 3, 0, 1, 0]])
def test_a_resample_equals_feeding_those_scenes(counts: list[int]) -> None:
    _, states = _recorded(SCENES)
    states.load(counts)
    merged = _values(states.module)
    direct = _suite()
    for scene, c in zip(sorted(SCENES), counts, strict=True):
        for _ in range(c):
            for b in SCENES[scene]:
                _feed(direct, b)
    assert merged == pytest.approx(_values(direct), rel=1e-9, nan_ok=True)


def test_replicates_vary_and_leave_the_full_pass() -> None:
    suite, states = _recorded(SCENES)
    full = _values(suite)
    keys = ["avg_map", "det_ap@0.5", "mean"]
    reps = states.replicates(lambda: _values(suite), keys, num=30, seed=0)
    assert reps.shape == (30, 3)
    assert reps[:, 0].std() > 0  # scenes differ, so the draws do
    # each replicate is the brute-force merge of its own draw
    counts = resample_counts(5, 30, seed=0)
    states.load(counts[7])
    assert _values(suite)["avg_map"] == pytest.approx(reps[7, 0], rel=1e-12)
    states.load(np.ones(5, dtype=np.int64))
    assert _values(suite) == pytest.approx(full, rel=1e-12, nan_ok=True)
    np.testing.assert_array_equal(  # the same draws again: the same numbers
        reps, states.replicates(lambda: _values(suite), keys, num=30, seed=0)
    )


def test_a_state_that_does_not_add_up_is_refused() -> None:
    with pytest.raises(ValueError, match=r"max_value reduces with .*allowed: sum or cat"):
        SceneStates(nn.ModuleDict({"m": MaxMetric()}))


def test_counts_must_match_the_scenes() -> None:
    _, states = _recorded(SCENES)
    with pytest.raises(ValueError, match="3 counts for 5 scenes"):
        states.load([1, 1, 1])
