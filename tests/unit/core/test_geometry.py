"""The coordinate convention and every warp, pinned with hand-made points and patterns."""

import math

import numpy as np
import pytest
import torch

from pedpnp.core.geometry import (
    BEVGrid,
    actor_to_scene,
    aggregate_occupancy,
    rasterize_discs,
    rasterize_discs_batched,
    rotated_roi_align,
    se2_inverse,
    se2_matrix,
    world_to_actor,
)

GRID = BEVGrid(-10.0, 10.0, -5.0, 5.0, 1.0)  # 10 rows (y) x 20 cols (x)


def test_grid_shape_and_hand_made_points():
    assert GRID.shape == (10, 20)
    pts = np.array([[-10.0, -5.0], [-9.5, -4.5], [0.2, 0.7], [9.99, 4.99], [3.0, -2.0]])
    rc = GRID.pixel_index(pts)
    # row from y, col from x
    assert rc.tolist() == [[0, 0], [0, 0], [5, 10], [9, 19], [3, 13]]


def test_pixel_world_round_trip_and_centres():
    rc = np.array([[0.5, 0.5], [9.5, 19.5], [3.25, 7.75]])
    xy = GRID.pixel_to_world(rc)
    assert np.allclose(xy[0], [-9.5, -4.5])
    assert np.allclose(xy[1], [9.5, 4.5])
    assert np.allclose(GRID.world_to_pixel(xy), rc)
    centres = GRID.cell_centres()
    assert centres.shape == (10, 20, 2)
    assert torch.allclose(centres[3, 13], torch.tensor([3.5, -1.5]))


def test_bad_grid_is_refused():
    with pytest.raises(ValueError, match="whole number"):
        BEVGrid(0.0, 10.0, 0.0, 10.0, 0.3)
    with pytest.raises(ValueError, match="must exceed"):
        BEVGrid(5.0, 1.0, 0.0, 10.0, 1.0)


def test_normalised_coordinates_match_grid_sample():
    """A one-hot cell is found by grid_sample at its metric centre through the affine."""
    feat = torch.zeros(1, 1, *GRID.shape)
    feat[0, 0, 3, 13] = 1.0
    xy1 = torch.tensor([3.5, -1.5, 1.0])
    uv = GRID.normalised_from_metric() @ xy1
    out = torch.nn.functional.grid_sample(feat, uv[:2].view(1, 1, 1, 2), align_corners=False)
    assert out.item() == pytest.approx(1.0)


def test_se2_inverse_and_world_to_actor():
    poses = torch.tensor([[1.0, 2.0, 0.3], [-4.0, 0.5, -2.0]])
    m = se2_matrix(poses)
    assert torch.allclose(se2_inverse(m) @ m, torch.eye(3).expand(2, 3, 3), atol=1e-6)
    # A point one metre ahead of an actor heading +90 degrees lies at +y of it in the ego frame.
    pose = torch.tensor([[2.0, 3.0, math.pi / 2]])
    local = world_to_actor(pose, torch.tensor([[[2.0, 4.0]]]))
    assert torch.allclose(local, torch.tensor([[[1.0, 0.0]]]), atol=1e-6)


def _blob(grid: BEVGrid, xy: tuple[float, float]) -> torch.Tensor:
    feat = torch.zeros(1, 1, *grid.shape)
    r, c = grid.pixel_index(np.array(xy))
    feat[0, 0, r, c] = 1.0
    return feat


def test_rotated_roi_align_of_known_pattern():
    """A blob 2 m to the actor's left lands at actor (0, +2) whatever the actor's heading."""
    scene = BEVGrid(-8.0, 8.0, -8.0, 8.0, 0.5)
    actor = BEVGrid.centred(16, 16, 0.5)
    heading = math.radians(30)
    pose = torch.tensor([[1.0, -1.0, heading]])
    # point at actor-frame (0, 2): ego = pose + R(heading) @ (0, 2)
    left = (1.0 - 2 * math.sin(heading), -1.0 + 2 * math.cos(heading))
    feat = torch.zeros(1, 1, *scene.shape)
    # paint a 3x3 patch so bilinear sampling at a rotated cell centre sees it fully
    r, c = scene.pixel_index(np.array(left))
    feat[0, 0, r - 1 : r + 2, c - 1 : c + 2] = 1.0
    out = rotated_roi_align(feat, scene, pose, torch.tensor([0]), actor)
    assert out.shape == (1, 1, 16, 16)
    ar, ac = actor.pixel_index(np.array([0.1, 2.1]))
    assert out[0, 0, ar, ac] > 0.9
    # the mirror point on the right sees nothing
    rr, rc = actor.pixel_index(np.array([0.1, -1.9]))
    assert out[0, 0, rr, rc] < 0.05


def test_rotated_roi_align_batches_frames_without_mixing():
    scene = BEVGrid(-4.0, 4.0, -4.0, 4.0, 1.0)
    actor = BEVGrid.centred(2, 2, 1.0)
    feat = torch.stack([torch.full((1, 8, 8), 1.0), torch.full((1, 8, 8), 2.0)])
    poses = torch.zeros(3, 3)
    out = rotated_roi_align(feat, scene, poses, torch.tensor([1, 0, 1]), actor)
    assert out[:, 0].mean((1, 2)).tolist() == [2.0, 1.0, 2.0]
    empty = rotated_roi_align(feat, scene, poses[:0], torch.tensor([], dtype=torch.long), actor)
    assert empty.shape == (0, 1, 2, 2)


def test_actor_to_scene_puts_actor_cell_at_its_world_position():
    scene = BEVGrid(-8.0, 8.0, -8.0, 8.0, 1.0)
    actor = BEVGrid.centred(8, 8, 1.0)
    maps = torch.zeros(1, 1, 8, 8)
    ar, ac = actor.pixel_index(np.array([2.5, 0.5]))  # 2.5 m ahead of the actor
    maps[0, 0, ar, ac] = 1.0
    pose = torch.tensor([[-3.0, 1.0, math.pi]])  # facing -x: ahead is towards -x
    out = actor_to_scene(maps, actor, pose, scene)
    r, c = scene.pixel_index(np.array([-3.0 - 2.5, 1.0 - 0.5]))
    assert out[0, 0].argmax().item() == r * scene.width + c
    assert out[0, 0, r, c] == pytest.approx(1.0, abs=1e-5)


def test_aggregation_keeps_mass_and_combines_independently():
    scene = BEVGrid(-10.0, 10.0, -10.0, 10.0, 0.8)
    actor = BEVGrid.centred(16, 16, 0.5)
    logits = torch.randn(2, 3, 16, 16)
    pmf = torch.softmax(logits.flatten(2), -1).view(2, 3, 16, 16)
    poses = torch.tensor([[1.0, 2.0, 0.4], [-3.0, -2.0, 2.0]])
    one = aggregate_occupancy(pmf[:1], actor, poses[:1], torch.tensor([0]), scene, 1)
    # a single actor fully inside the scene: P_agg sums to the pmf's mass, 1 per step
    assert torch.allclose(one.sum((2, 3)), torch.ones(1, 3), atol=1e-3)
    both = aggregate_occupancy(pmf, actor, poses, torch.tensor([0, 0]), scene, 1)
    other = aggregate_occupancy(pmf[1:], actor, poses[1:], torch.tensor([0]), scene, 1)
    assert torch.allclose(both, 1 - (1 - one) * (1 - other), atol=1e-5)
    # actors of different frames do not mix
    split = aggregate_occupancy(pmf, actor, poses, torch.tensor([0, 1]), scene, 2)
    assert torch.allclose(split[0], one[0], atol=1e-6)
    assert torch.allclose(split[1], other[0], atol=1e-6)


def test_aggregation_of_actor_half_outside_keeps_inside_mass():
    scene = BEVGrid(0.0, 8.0, -8.0, 8.0, 1.0)
    actor = BEVGrid.centred(8, 8, 1.0)
    pmf = torch.full((1, 1, 8, 8), 1 / 64)
    out = aggregate_occupancy(pmf, actor, torch.zeros(1, 3), torch.tensor([0]), scene, 1)
    assert out.sum().item() == pytest.approx(0.5, abs=1e-3)


def test_rasterize_discs_marks_centroid_cells_and_radius():
    grid = BEVGrid(0.0, 4.0, 0.0, 4.0, 1.0)
    centres = np.array([[[0.5, 0.5], [2.0, 2.0]], [[3.9, 0.1], [9.0, 9.0]]])
    valid = np.array([[True, True], [False, True]])
    occ = rasterize_discs(centres, valid, grid, radius=0.75)
    assert occ.shape == (2, 4, 4)
    assert occ[0].sum() == 1 and occ[0, 0, 0] == 1
    # a centroid on a cell corner covers the four cells whose centres are 0.71 m away
    assert occ[1].sum() == 4 and occ[1, 1:3, 1:3].all()
    # the invalid step of actor 1 and the off-grid position mark nothing more
    assert occ[0, 0, 3] == 0


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("radius", [0.0, 0.3, 0.75, 1.6])
def test_rasterize_discs_batched_equals_the_numpy_rasteriser(dtype, radius):
    """Every frame of the batched torch raster is the numpy raster of that frame's actors, cell
    for cell: random centres (some off the grid, some on cell edges and corners, NaN at invalid
    steps), float32 as the batches hold them and float64."""
    g = torch.Generator().manual_seed(int(radius * 10) + (dtype == torch.float64))
    grid = BEVGrid(-3.2, 4.0, -2.4, 2.4, 0.8)  # 6 rows x 9 cols
    N, T, B = 40, 3, 4
    lo = torch.tensor([grid.x_min - 1.5, grid.y_min - 1.5], dtype=torch.float64)
    span = torch.tensor([grid.x_max - grid.x_min + 3.0, grid.y_max - grid.y_min + 3.0]).double()
    centres = lo + torch.rand(N, T, 2, generator=g, dtype=torch.float64) * span
    on_edge = torch.rand(N, T, generator=g) < 0.2
    snapped = torch.stack(
        [
            grid.x_min + torch.randint(-1, grid.width + 2, (N, T), generator=g) * grid.resolution,
            grid.y_min + torch.randint(-1, grid.height + 2, (N, T), generator=g) * 0.8,
        ],
        -1,
    ).double()
    centres = torch.where(on_edge[..., None], snapped, centres).to(dtype)
    valid = torch.rand(N, T, generator=g) < 0.8
    centres[~valid] = float("nan")  # never read
    batch_idx = torch.randint(0, B - 1, (N,), generator=g)  # frame B - 1 stays empty
    out = rasterize_discs_batched(centres, valid, batch_idx, B, grid, radius)
    assert out.shape == (B, T, *grid.shape) and out.dtype == torch.bool
    for b in range(B):
        sel = (batch_idx == b).numpy()
        want = rasterize_discs(centres.numpy()[sel], valid.numpy()[sel], grid, radius)
        np.testing.assert_array_equal(out[b].numpy(), want.astype(bool), err_msg=f"frame {b}")
    assert not out[B - 1].any()  # the frame without actors stays empty
    assert all(out[b].sum() >= 5 for b in range(B - 1))  # the others are drawn
    if radius == 1.6:  # a disc of 1.6 m holds more than the centroid's cell
        assert out.sum() > (valid & grid.contains(centres.double())).sum()


def test_rasterize_discs_batched_of_no_actor_and_hand_made_discs():
    grid = BEVGrid(0.0, 4.0, 0.0, 4.0, 1.0)
    none = rasterize_discs_batched(
        torch.zeros(0, 2, 2),
        torch.zeros(0, 2, dtype=torch.bool),
        torch.zeros(0).long(),
        3,
        grid,
        0.5,
    )
    assert none.shape == (3, 2, 4, 4) and not none.any()
    # the numpy test's hand-made case, actor 1 drawn into frame 1
    centres = torch.tensor([[[0.5, 0.5], [2.0, 2.0]], [[3.9, 0.1], [9.0, 9.0]]])
    valid = torch.tensor([[True, True], [False, True]])
    occ = rasterize_discs_batched(centres, valid, torch.tensor([0, 1]), 2, grid, 0.75)
    assert occ[0, 0].sum() == 1 and occ[0, 0, 0, 0]
    assert occ[0, 1].sum() == 4 and occ[0, 1, 1:3, 1:3].all()  # a corner: four cells 0.71 m away
    assert not occ[1].any()  # actor 1: invalid at step 0, off the grid at step 1
