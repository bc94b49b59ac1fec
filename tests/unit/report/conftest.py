"""A fake ``eval/<variant>/seed<k>/`` tree with hand-written numbers, and the paper's tables.

Scene average mAP per variant and seed (the numbers the table tests check by hand):

============== ======================= =====================================
variant        seeds: scene_avg_map    what it exercises
============== ======================= =====================================
sagnn          0: .30  1: .32  2: .34  the reference row: 32.00 ± 2.00
fcn            0: .25  1: .26  2: .30  27.00 ± 2.65, paired t against sagnn
fcn_coordconv  0: .28                  one seed: "28.00", no test
stgat          0: .10  1: .14          paired t over two common seeds
spagnn         3: .20  4: .22          no common seed: Welch t
drfnet         0..2, NLL null at 0     NaN seed: "(n=2)"
sagnn_no_ss    0: .36  1: .40          the w/o SS row (vs sagnn, with SS)
sagnn_w1-1-1-1 0..2                    a λ row
extra          0                       in no table: ignored
============== ======================= =====================================
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
import pytest

AVG_MAP: dict[str, dict[int, float]] = {
    "sagnn": {0: 0.30, 1: 0.32, 2: 0.34},
    "fcn": {0: 0.25, 1: 0.26, 2: 0.30},
    "fcn_coordconv": {0: 0.28},
    "stgat": {0: 0.10, 1: 0.14},
    "spagnn": {3: 0.20, 4: 0.22},
    "drfnet": {0: 0.21, 1: 0.23, 2: 0.25},
    "sagnn_no_ss": {0: 0.36, 1: 0.40},
    "sagnn_w1-1-1-1": {0: 0.31, 1: 0.33, 2: 0.32},
    "extra": {0: 0.5},
}
#: Other keys: BASE[key] + 0.1 * seed + OFFSET[variant] + a seed- and variant-dependent wobble.
BASE = {
    "scene_final_map": 0.15,
    "scene_ace": 2.0,
    "scene_mce": 5.0,
    "motion_nll_final": 4.0,
    "motion_expected_rmse_final": 2.3,
    "motion_argmax_rmse_final": 1.7,
    "motion_min_rmse_25_final": 0.7,
    # the constant-velocity reference on each row's pairs
    "reference_cv_nll_final": 3.0,
    "reference_cv_expected_rmse_final": 1.5,
    "reference_cv_argmax_rmse_final": 1.2,
    "reference_cv_min_rmse_25_final": 0.5,
    "det_ap_0.3": 0.70,
    "det_ap_0.5": 0.80,
    "det_ap_1": 0.82,  # the nuScenes detection table's distances
    "det_ap_2": 0.84,
    "det_ap_4": 0.86,
    # the mechanism table's columns
    "agg_avg_map": 0.05,
    "missed_scene_ap": 0.04,
    "missed_agg_ap": 0.03,
    "missed_scene_prob": 0.02,
    "missed_agg_prob": 0.01,
    "missed_scene_prob_unoccupied": 0.005,
    "missed_agg_prob_unoccupied": 0.004,
    "missed_scene_recall": 0.03,
    "missed_agg_recall": 0.0,
    "op_recall": 0.6,
    "op_precision": 0.5,
}
OFFSET = {v: 0.01 * i for i, v in enumerate(AVG_MAP)}
T, NB = 3, 50

#: The paper's ATG4D tables (``paper_tables.csv``) plus one nuScenes row the reader must skip.
PAPER_CSV = """\
table,dataset,model,avg_map,final_map,ace,mce,nll,expected_rmse,argmax_rmse,min_rmse_25,lambda1,lambda2,lambda3,lambda4,det_map_0.3m,det_map_0.5m
main,atg4d,stgat,17.63,5.34,7.77,22.11,5.28,3.75,2.26,1.15,,,,,,
main,atg4d,social_stgcnn,32.41,12.71,9.85,25.40,4.78,2.65,1.74,0.94,,,,,,
main,atg4d,spagnn,33.51,12.59,7.99,15.99,4.67,2.59,1.73,0.88,,,,,,
main,atg4d,multipath,35.09,16.60,11.06,18.70,4.18,2.30,1.71,0.86,,,,,,
main,atg4d,drfnet,32.00,15.53,5.74,10.40,4.11,2.26,1.72,0.75,,,,,,
main,atg4d,sagnn,37.69,19.28,1.21,2.55,4.02,2.33,1.70,0.73,,,,,,
ablation,atg4d,fcn,32.84,15.71,4.76,9.15,4.55,3.40,2.42,0.92,,,,,,
ablation,atg4d,fcn_coordconv,33.47,16.31,4.44,6.02,4.24,2.44,1.83,0.78,,,,,,
ablation,atg4d,sagnn_no_scene,34.02,16.78,2.54,5.92,4.06,2.32,1.72,0.74,,,,,,
ablation,atg4d,sagnn_no_s2a,38.42,20.78,1.34,3.05,4.27,2.46,1.84,0.78,,,,,,
ablation,atg4d,sagnn,37.69,19.28,1.21,2.55,4.02,2.33,1.70,0.73,,,,,,
lambdas,atg4d,sagnn,37.72,,4.29,,4.01,2.34,1.68,,1.0,1.0,1.0,1.0,73.57,81.55
lambdas,atg4d,sagnn,37.52,,3.00,,4.06,2.38,1.74,,1.0,1.0,0.5,1.0,74.58,81.88
lambdas,atg4d,sagnn,37.69,,1.21,,4.02,2.33,1.70,,1.0,1.0,1.0,0.5,73.45,81.06
lambdas,atg4d,sagnn,37.48,,3.12,,4.03,2.30,1.69,,1.0,1.0,2.0,1.0,72.32,80.55
lambdas,atg4d,sagnn,38.53,,2.26,,4.02,2.35,1.70,,1.0,1.0,1.0,2.0,73.47,81.11
scheduled_sampling,atg4d,sagnn_without_ss,22.98,10.70,28.96,57.22,4.42,2.72,1.88,0.80,,,,,,
scheduled_sampling,atg4d,sagnn,37.69,19.28,1.21,2.55,4.02,2.33,1.70,0.73,,,,,,
main,nuscenes,sagnn,19.74,7.08,19.09,29.72,3.77,1.33,1.05,0.37,,,,,,
"""


def metrics_for(variant: str, seed: int) -> dict[str, float | None]:
    """The metrics.json content of one fake evaluation."""
    out: dict[str, float | None] = {
        "schema": "pedpnp.metrics/1",
        "split": "test",
        "num_steps": T,
        "dt": 0.5,
        "scene_avg_map": AVG_MAP.get(variant, {}).get(seed, 0.2),
    }
    o = OFFSET.get(variant, 0.0)
    wobble = 0.003 * ((seed + 1) * (round(100 * o) + 2) % 11)  # differences vary between seeds
    out |= {k: v + 0.1 * seed + o + wobble for k, v in BASE.items()}
    for t in range(1, T + 1):
        out[f"scene_ap_step{t}"] = 0.1 * t + o
    out["reference_cv_nll_final"] += 0.05 * seed**2  # its own seed-to-seed variation
    if variant == "drfnet" and seed == 0:
        out["motion_nll_final"] = None  # recall point never reached
    return out


def curves_for(variant: str) -> dict[str, np.ndarray]:
    """Small curves.npz arrays: monotone PR curves that differ per variant and step."""
    thr = np.arange(NB) / NB
    o = OFFSET.get(variant, 0.0)
    recall = np.stack([(1 - thr) ** (1 + t + o) for t in range(T)])
    precision = np.stack([np.clip(0.1 + (0.5 + o) * thr + 0.05 * t, 0, 1) for t in range(T)])
    count = np.array([900, 50, 20, 0, 5, 0, 3, 1, 0, 2], dtype=np.int64)
    conf = np.linspace(0.05, 0.95, 10)
    arrays = {
        "scene.precision": precision,
        "scene.recall": recall,
        "scene.thresholds": thr,
        "agg.precision": precision * 0.9,
        "agg.recall": recall * 0.8,
        "agg.thresholds": thr,
        "calibration.bin_accuracy": np.clip(conf + o, 0, 1),
        "calibration.bin_confidence": conf,
        "calibration.bin_count": count,
    }
    return arrays


@dataclass
class FakeEval:
    """Paths of the fake tree and of the paper CSV."""

    root: Path
    paper: Path

    def add(self, variant: str, seed: int, panels: int = 2) -> Path:
        """Write one evaluation folder (metrics.json, curves.npz, ``panels`` BEV PNGs)."""
        d = self.root / variant / f"seed{seed}"
        (d / "figures").mkdir(parents=True, exist_ok=True)
        (d / "metrics.json").write_text(json.dumps(metrics_for(variant, seed)))
        np.savez_compressed(d / "curves.npz", **curves_for(variant))
        img = np.zeros((20, 40, 3))
        img[..., seed % 3] = 1.0
        for j in range(panels):
            plt.imsave(d / "figures" / f"bev_{j:02d}.png", img)
        return d


def make_fake_eval(root: Path) -> FakeEval:
    """Every variant and seed of :data:`AVG_MAP` under ``root``; ``fcn`` lacks ``bev_01.png``."""
    paper = root / "paper_tables.csv"
    paper.write_text(PAPER_CSV)
    fe = FakeEval(root / "eval", paper)
    for variant, seeds in AVG_MAP.items():
        for seed in seeds:
            fe.add(variant, seed, panels=1 if variant == "fcn" else 2)
    return fe


@pytest.fixture
def fake_eval(tmp_path: Path) -> FakeEval:
    """A fresh fake tree, for tests that change it."""
    return make_fake_eval(tmp_path)


@pytest.fixture
def empty_eval(tmp_path: Path) -> FakeEval:
    """A tree with nothing evaluated yet (:meth:`FakeEval.add` fills it)."""
    paper = tmp_path / "paper_tables.csv"
    paper.write_text(PAPER_CSV)
    return FakeEval(tmp_path / "eval", paper)


@pytest.fixture(scope="module")
def shared_eval(tmp_path_factory: pytest.TempPathFactory) -> FakeEval:
    """One fake tree per test module, for tests that only read it."""
    return make_fake_eval(tmp_path_factory.mktemp("shared"))
