"""The information check's parts: the maps of one batch, their metrics, its config checks."""

from __future__ import annotations

import pytest
import torch
from omegaconf import OmegaConf
from tests.helpers.factories import make_batch, make_module

from pedpnp.cli.evaluate import EvaluateConfigError
from pedpnp.cli.evidence import (
    EvidenceMetrics,
    _maps,
    check_evidence_config,
    evidence_table,
    variant_name,
)
from pedpnp.metrics.suite import match_detections
from pedpnp.models.evidence import fuse


@pytest.fixture
def module_and_batch():
    torch.manual_seed(0)
    module = make_module(detection={"score_threshold": 0.01}).eval()
    module.net.op_threshold.fill_(0.5)  # an untrained detector scores near 0.5: some are cut
    return module, make_batch(seed=1)


def test_maps_hold_p_agg_the_scene_output_and_every_variant(module_and_batch) -> None:
    module, batch = module_and_batch
    speeds, weights = [0.0, 1.0], [1e-9, 2.0]
    with torch.no_grad():
        maps, occupancy, (future, valid, frame) = _maps(module, batch, speeds, weights, 2, 0.5)
        pred = module.net.predict(batch)
    names = {variant_name(k, s, w) for k in ("fused", "shifted") for s in speeds for w in weights}
    assert set(maps) == {"agg", "scene"} | names
    agg = pred.output.p_agg.clamp(0, 1)
    torch.testing.assert_close(maps["agg"], agg)
    for name in names:
        assert maps[name].shape == agg.shape
        assert bool((maps[name] >= agg - 1e-6).all())  # the noisy-or never lowers P_agg
    torch.testing.assert_close(maps[variant_name("fused", 1.0, 1e-9)], agg)
    # the missed truths: those no kept detection matched, by the metrics' own matching
    match = match_detections(pred.detections, batch, module.match_radius)
    assert future.shape[0] == batch.gt_boxes.shape[0] - int((match >= 0).sum())
    assert occupancy is batch.occupancy and future.shape[1:] == batch.gt_future.shape[1:]
    assert valid.shape == future.shape[:2] and frame.shape == future.shape[:1]


def test_evidence_metrics_give_a_map_equal_to_p_agg_its_numbers(module_and_batch) -> None:
    module, batch = module_and_batch
    with torch.no_grad():
        maps, occupancy, missed = _maps(module, batch, [1.0], [1e-9, 4.0], 2, 0.5)
    names = list(maps)
    metrics = EvidenceMetrics(names, 2, module.net.scene_grid, 0.3, 1000)
    metrics.update(maps, occupancy, missed)
    v = metrics.compute()
    tiny = variant_name("fused", 1.0, 1e-9)
    assert v[f"{tiny}/avg_map"] == pytest.approx(v["agg/avg_map"])
    assert v[f"{tiny}/missed_ap"] == pytest.approx(v["agg/missed_ap"], nan_ok=True)
    assert set(metrics.compute(["agg"])) == {"agg/avg_map", "agg/missed_ap"}


def test_fused_evidence_at_the_missed_pedestrians_raises_their_ap() -> None:
    """A map that puts evidence exactly on a missed pedestrian's cells finds it better than
    P_agg alone; the same evidence shifted away does not."""
    from pedpnp.core.geometry import BEVGrid

    grid = BEVGrid(-4.0, 4.0, -4.0, 4.0, 1.0)  # 8 x 8
    occupancy = torch.zeros(1, 1, 8, 8)
    occupancy[0, 0, 2, 2] = 1  # a missed pedestrian at cell (2, 2)
    centre = grid.cell_centres()[2, 2]
    missed = (centre.view(1, 1, 2), torch.ones(1, 1, dtype=torch.bool), torch.zeros(1).long())
    agg = torch.full((1, 1, 8, 8), 0.1)
    ev = torch.zeros(1, 1, 8, 8)
    ev[0, 0, 2, 2] = 0.5
    maps = {"agg": agg, "fused": fuse(agg, ev, 1.0), "shifted": fuse(agg, ev.roll(3, -1), 1.0)}
    metrics = EvidenceMetrics(list(maps), 1, grid, 0.3, 1000)
    metrics.update(maps, occupancy, missed)
    v = metrics.compute()
    assert v["fused/missed_ap"] == pytest.approx(1.0)
    assert v["shifted/missed_ap"] < v["agg/missed_ap"] + 1e-9


@pytest.mark.parametrize(
    "node, key",
    [
        ({"speeds": [], "weights": [1.0], "shift_m": 8}, "speeds"),
        ({"speeds": [-1.0], "weights": [1.0], "shift_m": 8}, "speeds"),
        ({"speeds": [1.0], "weights": [0.0], "shift_m": 8}, "weights"),
        ({"speeds": [1.0], "weights": [1.0], "shift_m": 0}, "shift_m"),
    ],
)
def test_check_evidence_config_names_the_bad_key(node: dict, key: str) -> None:
    with pytest.raises(EvaluateConfigError, match=f"evidence.{key}"):
        check_evidence_config(OmegaConf.create(node))


def test_evidence_table_rows_and_intervals() -> None:
    d = {"mean": 0.01, "sd": 0.002, "lo": 0.005, "hi": 0.015}
    keys = ["scene", "fused_by_missed_ap", "shifted_by_missed_ap", "fused_by_avg_map",
            "shifted_by_avg_map"]  # fmt: skip
    result = {
        "selected_on_val": {
            "missed_ap": {"speed_m_s": 1.4, "weight": 2.0},
            "avg_map": {"speed_m_s": 0.7, "weight": 0.5},
        },
        "shift_m": 8.0,
        "test": {k: {"missed_ap": 0.03, "avg_map": 0.2} for k in ["agg", *keys]},
        "test_differences": {f"{k}-agg/{e}": d for k in keys for e in ("missed_ap", "avg_map")},
        "bootstrap": {"replicates": 200, "seed": 0, "scenes": 40},
        "op_threshold": 0.62,
        "checkpoint": "x.ckpt",
    }
    text = evidence_table(result)
    assert text.count("\n| ") == 6  # header + 6 rows, the first after the title line
    assert "+1.00 [+0.50, +1.50]" in text and "speed 1.4 m/s, weight 2" in text
    assert "40 scenes" in text and "200 paired resamples" in text


class _Scenes:
    def __init__(self, n: int) -> None:
        self.batch_scenes = list(range(n))


class _FakeData:
    """Two validation and three test 'scenes' of one hand-made batch each."""

    def __init__(self) -> None:
        self.spec = OmegaConf.create({"dt": 0.5})
        self.batches = {"val": [make_batch(seed=s) for s in (1, 2)],
                        "test": [make_batch(seed=s) for s in (3, 4, 5)]}  # fmt: skip
        self.eval_batches = {k: _Scenes(len(v)) for k, v in self.batches.items()}

    def setup(self, stage: str) -> None:
        pass

    def val_dataloader(self):
        return list(self.batches["val"])

    def test_dataloader(self):
        return list(self.batches["test"])


def test_run_evidence_chooses_on_val_scores_on_test_and_writes_both_files(
    module_and_batch, tmp_path, monkeypatch
) -> None:
    import json

    import pedpnp.cli.evidence as ev

    module, _ = module_and_batch
    data = _FakeData()
    monkeypatch.setattr(ev, "load_for_evaluation", lambda cfg: (module, data, "x.ckpt", None))
    cfg = OmegaConf.create({
        "ckpt": "x.ckpt", "out_dir": str(tmp_path),
        "evidence": {"speeds": [0.0, 1.0], "weights": [0.5, 2.0], "shift_m": 3.2},
        "bootstrap": {"replicates": 20, "seed": 0},
        "trainer": {"enable_progress_bar": False},
    })  # fmt: skip
    result = ev.run_evidence(cfg)
    saved = json.loads((tmp_path / "evidence.json").read_text())
    assert saved == json.loads(json.dumps(result))
    assert (tmp_path / "evidence.md").read_text() == ev.evidence_table(saved)
    val = saved["val"]
    for e in ("missed_ap", "avg_map"):
        sel = saved["selected_on_val"][e]
        best = max(
            (val[f"{variant_name('fused', s, w)}/{e}"] for s in (0.0, 1.0) for w in (0.5, 2.0)),
        )
        assert val[f"{variant_name('fused', sel['speed_m_s'], sel['weight'])}/{e}"] == best
        # the test number of the chosen map is the grid's own test number
        name = saved["maps"][f"fused_by_{e}"]
        assert saved["test"][f"fused_by_{e}"][e] == saved["test_grid"][f"{name}/{e}"]
    assert saved["bootstrap"] == {"replicates": 20, "seed": 0, "scenes": 3}
    assert saved["shift_m"] == pytest.approx(3.2)  # 2 cells of the 1.6 m scene grid
    d = saved["test_differences"]["scene-agg/avg_map"]
    assert d["lo"] <= d["mean"] <= d["hi"]


def test_run_evidence_refuses_a_checkpoint_without_an_operating_point(
    module_and_batch, tmp_path, monkeypatch
) -> None:
    import pedpnp.cli.evidence as ev

    module, _ = module_and_batch
    module.net.op_threshold.fill_(float("nan"))
    monkeypatch.setattr(ev, "load_for_evaluation", lambda cfg: (module, _FakeData(), "x", None))
    cfg = OmegaConf.create({"ckpt": "x", "out_dir": str(tmp_path),
                            "evidence": {"speeds": [1.0], "weights": [1.0], "shift_m": 8}})  # fmt: skip
    with pytest.raises(EvaluateConfigError, match="operating point"):
        ev.run_evidence(cfg)
    assert not (tmp_path / "evidence.json").exists()
