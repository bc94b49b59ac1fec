"""Scene-aligned evaluation batches: every frame once, in order, no batch across two scenes."""

from __future__ import annotations

from pathlib import Path

import pytest

from pedpnp.data.datamodule import SceneBatchSampler
from pedpnp.data.simtown.datamodule import SimTownDataModule
from pedpnp.data.spec import SPEC_FIELDS

SIM = dict(x_min=-12.0, x_max=12.0, y_min=-12.0, y_max=12.0, resolution=0.5, num_sweeps=1)
SIM.update(horizon=1.0, dt=0.5, frames_per_scene=3, num_pedestrians=5, beams=8, azimuth_steps=90)


@pytest.mark.parametrize(
    ("scenes", "size", "batches", "owners"),
    [
        ([0, 0, 0, 1, 1, 1], 2, [[0, 1], [2], [3, 4], [5]], [0, 0, 1, 1]),
        ([0, 0, 1, 2, 2, 2, 2], 4, [[0, 1], [2], [3, 4, 5, 6]], [0, 1, 2]),
        ([3, 3, 3], 1, [[0], [1], [2]], [3, 3, 3]),
        ([], 4, [], []),
    ],
)
def test_batches_never_mix_scenes(scenes, size, batches, owners) -> None:
    s = SceneBatchSampler(scenes, size)
    assert list(s) == batches and s.batch_scenes == owners and len(s) == len(batches)


def test_batch_size_below_one_is_refused() -> None:
    with pytest.raises(ValueError, match=r"data\.batch_size must be >= 1"):
        SceneBatchSampler([0, 0], 0)


def test_the_test_loader_cuts_at_scenes(tmp_path: Path) -> None:
    dm = SimTownDataModule(
        spec={k: v for k, v in SIM.items() if k in SPEC_FIELDS},
        sim={k: v for k, v in SIM.items() if k not in SPEC_FIELDS},
        voxel=dict(z_min=0.0, z_max=1.2, z_res=0.4),
        splits={"train": [0, 1], "val": [100000, 1], "test": [200000, 2]},
        cache_dir=str(tmp_path),
        batch_size=2,
    )
    dm.prepare_data()
    dm.setup("test")
    sizes = [b.num_frames for b in dm.test_dataloader()]
    assert sizes == [2, 1, 2, 1]  # 3 frames per scene, batches of 2 cut at the scene
    assert dm.eval_batches["test"].batch_scenes == [0, 0, 1, 1]
    assert dm.load("test").scene_names == ["scene_200000", "scene_200001"]
    assert sum(1 for _ in dm.train_dataloader()) == 2  # training batches are not cut
