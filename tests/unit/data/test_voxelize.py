"""Voxelizer counts and channel layout on a hand-made cloud."""

import numpy as np
import pytest

from pedpnp.core.geometry import BEVGrid
from pedpnp.data.voxelize import Voxelizer


def test_hand_made_cloud_lands_in_the_right_voxels():
    vox = Voxelizer(BEVGrid(0.0, 4.0, 0.0, 2.0, 1.0), z_min=0.0, z_max=2.0, z_res=0.5, num_sweeps=2)
    assert vox.channels == 8
    pts = np.array(
        [
            [0.5, 0.5, 0.1, 0],  # row 0, col 0, z bin 0, sweep 0 -> channel 0
            [0.6, 0.4, 0.2, 0],  # same voxel: occupancy stays 1
            [3.5, 1.5, 1.9, 1],  # row 1, col 3, z bin 3, sweep 1 -> channel 7
            [2.2, 0.9, 0.75, 1],  # row 0, col 2, z bin 1, sweep 1 -> channel 5
            [5.0, 0.5, 0.5, 0],  # outside x
            [1.0, 1.0, 2.5, 0],  # above z_max
            [1.0, 1.0, 0.5, 2],  # sweep beyond num_sweeps
        ],
        np.float32,
    )
    out = vox(pts)
    assert out.shape == (8, 2, 4)
    assert out.sum() == 3
    assert out[0, 0, 0] == 1 and out[7, 1, 3] == 1 and out[5, 0, 2] == 1


def test_empty_cloud_and_bad_range():
    vox = Voxelizer(BEVGrid(0.0, 4.0, 0.0, 2.0, 1.0), 0.0, 2.0, 0.5, 1)
    assert vox(np.zeros((0, 4), np.float32)).sum() == 0
    with pytest.raises(ValueError, match="whole number"):
        Voxelizer(BEVGrid(0.0, 4.0, 0.0, 2.0, 1.0), 0.0, 2.0, 0.3, 1)
