import math

import numpy as np
import pytest
import torch

from model.data.format import load_cloud
from model.errors import VxpError
from model.nets.voxelize import VoxelConfig, Voxelizer
from tests.paths import KITTI_OBJECT

KITTI_SCAN = KITTI_OBJECT / "velodyne/000000.bin"
SMALL = VoxelConfig(range_min=(0.0, -2.0, -1.0), range_max=(4.0, 2.0, 1.0), voxel_size=(1.0, 1.0, 0.5), max_points=3,
                    max_voxels=50)


def reference_voxelize(points: np.ndarray, config: VoxelConfig):
    """Loop-based statement of the documented rule, to check the vectorised one against."""
    low, size, grid = np.array(config.range_min), np.array(config.voxel_size), np.array(config.grid_size)
    order: list[tuple[int, int, int]] = []
    members: dict[tuple[int, int, int], list[np.ndarray]] = {}
    for p in points:
        if not np.isfinite(p).all():
            continue
        cell = np.floor((p[:3] - low) / size).astype(int)
        if (cell < 0).any() or (cell >= grid).any():
            continue
        zyx = (int(cell[2]), int(cell[1]), int(cell[0]))
        if zyx not in members:
            if len(order) == config.max_voxels:
                continue
            order.append(zyx)
            members[zyx] = []
        if len(members[zyx]) < config.max_points:
            members[zyx].append(p)
    voxels = np.zeros((len(order), config.max_points, points.shape[1]), np.float32)
    for i, zyx in enumerate(order):
        voxels[i, : len(members[zyx])] = members[zyx]
    return voxels, np.array([len(members[k]) for k in order]), np.array(order).reshape(-1, 3)


def random_cloud(n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    xyz = torch.rand(n, 3, generator=g) * torch.tensor([5.0, 5.0, 2.5]) - torch.tensor([0.5, 2.5, 1.25])
    return torch.cat([xyz, torch.rand(n, 1, generator=g)], dim=1)


def test_paper_defaults_give_the_110_cube():
    config = VoxelConfig()
    assert config.grid_size == (110, 110, 110)
    assert config.spatial_shape == [110, 110, 110]
    assert (config.max_points, config.max_voxels) == (35, 10000)


def test_matches_the_documented_rule_on_random_clouds():
    for seed in range(3):
        cloud = random_cloud(400, seed)
        cloud[::37, 1] = float("nan")
        voxels, num_points, coords = Voxelizer(SMALL)(cloud)
        ref_voxels, ref_counts, ref_coords = reference_voxelize(cloud.numpy(), SMALL)
        np.testing.assert_array_equal(coords.numpy(), ref_coords)
        np.testing.assert_array_equal(num_points.numpy(), ref_counts)
        np.testing.assert_array_equal(voxels.numpy(), ref_voxels)


def test_voxel_order_of_first_appearance_and_points_in_input_order():
    points = torch.tensor([[3.5, 0.5, 0.1, 1.0], [0.5, -1.5, -0.9, 2.0], [3.2, 0.1, 0.3, 3.0], [0.1, -1.9, -0.6, 4.0]])
    voxels, num_points, coords = Voxelizer(SMALL)(points)
    assert coords.tolist() == [[2, 2, 3], [0, 0, 0]]  # (z, y, x) of the first point's voxel first
    assert num_points.tolist() == [2, 2]
    assert voxels[0, :2, 3].tolist() == [1.0, 3.0] and voxels[1, :2, 3].tolist() == [2.0, 4.0]
    assert torch.count_nonzero(voxels[:, 2]) == 0  # zero padding up to M


def test_range_is_half_open_and_limits_drop_the_excess():
    points = torch.tensor([[0.0, -2.0, -1.0], [4.0, 0.0, 0.0], [1.0, 2.0, 0.0], [1.0, 0.0, 1.0], [-0.01, 0.0, 0.0]])
    _, num_points, coords = Voxelizer(SMALL)(points)
    assert coords.tolist() == [[0, 0, 0]] and num_points.tolist() == [1]  # only the lower corner is inside

    tiny = VoxelConfig(SMALL.range_min, SMALL.range_max, SMALL.voxel_size, max_points=2, max_voxels=2)
    crowd = torch.tensor([[0.5, 0.5, 0.2]] * 5 + [[1.5, 0.5, 0.2], [2.5, 0.5, 0.2]])
    voxels, num_points, coords = Voxelizer(tiny)(crowd)
    assert voxels.shape == (2, 2, 3) and num_points.tolist() == [2, 1]  # 5 points cut to M = 2
    assert coords[:, 2].tolist() == [0, 1]  # the third voxel (x = 2) is beyond max_voxels


def test_non_finite_and_huge_points_are_dropped_and_empty_input_is_defined():
    voxelizer = torch.jit.script(Voxelizer(SMALL))
    bad = torch.tensor([[float("nan"), 0.0, 0.0], [0.5, float("inf"), 0.0], [0.5, 0.5, -float("inf")],
                        [1e30, 0.0, 0.0]])
    for cloud in (bad, torch.zeros(0, 4)):
        voxels, num_points, coords = voxelizer(cloud)
        assert voxels.shape[0] == num_points.shape[0] == coords.shape[0] == 0
        assert voxels.shape[1:] == (3, cloud.shape[1]) and coords.shape[1] == 3


def test_batch_adds_the_batch_column_in_list_order():
    a, b = random_cloud(100, 0), random_cloud(80, 1)
    voxelizer = Voxelizer(SMALL)
    voxels, num_points, coords = voxelizer.batch([a, torch.zeros(0, 4), b])
    va, _, ca = voxelizer(a)
    vb, _, cb = voxelizer(b)
    assert coords[:, 0].tolist() == [0] * len(ca) + [2] * len(cb)
    assert torch.equal(coords[:, 1:], torch.cat([ca, cb])) and torch.equal(voxels, torch.cat([va, vb]))
    assert num_points.shape[0] == len(ca) + len(cb)


def test_scripted_equals_eager_and_is_deterministic():
    cloud = random_cloud(2000, 3)
    eager = Voxelizer(SMALL)
    scripted = torch.jit.script(eager)
    first = eager(cloud)
    for again in (eager(cloud), scripted(cloud)):
        assert all(torch.equal(x, y) for x, y in zip(first, again))


def test_bad_input_raises_a_clear_error():
    with pytest.raises(VxpError, match="N x C"):
        Voxelizer()(torch.zeros(10, 2))
    with pytest.raises(VxpError, match="floating point"):
        Voxelizer()(torch.zeros(10, 3, dtype=torch.long))
    with pytest.raises(VxpError, match="voxel_size"):
        VoxelConfig(voxel_size=(0.4, 0.0, 0.2))
    with pytest.raises(VxpError, match="range_max"):
        VoxelConfig(range_min=(0.0, 0.0, 0.0), range_max=(1.0, 0.0, 1.0))


def test_real_kitti_scan_respects_grid_and_limits():
    cloud = torch.from_numpy(load_cloud(KITTI_SCAN))
    config = VoxelConfig()
    voxels, num_points, coords = Voxelizer(config)(cloud)
    assert 0 < voxels.shape[0] <= config.max_voxels and int(num_points.max()) <= config.max_points
    assert ((coords >= 0) & (coords < 110)).all()
    # every stored point lies in the box of its voxel
    real = torch.arange(config.max_points)[None, :] < num_points[:, None]
    cell = torch.floor((voxels[..., :3] - torch.tensor(config.range_min)) / torch.tensor(config.voxel_size)).long()
    assert torch.equal(cell[real], coords.flip(1)[:, None, :].expand_as(cell)[real])
    assert math.isclose(float(voxels[~real].abs().sum()), 0.0)
