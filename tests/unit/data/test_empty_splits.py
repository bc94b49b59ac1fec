"""Empty SimTown splits: an empty train split is a config error at construction; an empty val or
test split (``pedpnp.simulate`` may skip them) is refused when loaded, naming the config key."""

from __future__ import annotations

from pathlib import Path

import pytest

from pedpnp.data.cache import DataFileError
from pedpnp.data.simtown.datamodule import SimTownDataModule

SPEC = dict(x_min=-12.0, x_max=12.0, y_min=-12.0, y_max=12.0, resolution=0.5, num_sweeps=1)
SPEC.update(horizon=1.0, dt=0.5)
VOXEL = dict(z_min=0.0, z_max=1.2, z_res=0.4)


def _dm(tmp_path: Path, splits: dict[str, list[int]]) -> SimTownDataModule:
    return SimTownDataModule(spec=SPEC, voxel=VOXEL, splits=splits, cache_dir=str(tmp_path))


@pytest.mark.parametrize(
    ("splits", "fragment"),
    [
        ({"train": [0, 0]}, "data.splits.train=[0, 0]: the train split would have no scenes"),
        ({"train": [0, 2], "test": [5, -1]}, "data.splits.test=[5, -1]"),
    ],
)
def test_an_empty_train_split_is_refused_at_construction(tmp_path, splits, fragment):
    with pytest.raises(ValueError) as err:
        _dm(tmp_path, splits)
    assert fragment in str(err.value)


@pytest.mark.parametrize("split", ["val", "test"])
def test_an_empty_val_or_test_split_is_refused_when_loaded(tmp_path, split):
    dm = _dm(tmp_path, {"train": [0, 1], split: [100, 0]})
    with pytest.raises(
        DataFileError, match=rf"the {split} split has no frames \(check data\.splits\.{split}"
    ):
        dm.load(split)
