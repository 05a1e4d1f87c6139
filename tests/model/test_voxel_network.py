import pytest
import torch

from model.errors import VxpError
from model.nets.sparse_conv import SparseConv3d, SubMConv3d
from model.nets.voxel_network import VoxelNetwork, VoxelNetworkConfig, parameter_count
from model.nets.voxelize import VoxelConfig, Voxelizer

# A 22^3 grid (22 -> 11 -> 11 -> 6) and narrow widths keep these tests fast; the paper preset is checked by size.
SMALL_GRID = VoxelConfig(range_min=(0.0, -4.4, -2.2), range_max=(8.8, 4.4, 2.2), voxel_size=(0.4, 0.4, 0.2),
                         max_points=8, max_voxels=2000)
NARROW = VoxelNetworkConfig(vfe_channels=(4, 8, 8), conv_input=4, encoder1=(4,), encoder2=(8, 8, 8),
                            encoder3=(8, 12, 12), out_channels=6)


def cloud(n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, 3, generator=g) * torch.tensor([8.8, 8.8, 4.4]) - torch.tensor([0.0, 4.4, 2.2])


def run(net: VoxelNetwork, clouds: list[torch.Tensor]):
    voxels, num_points, coords = Voxelizer(SMALL_GRID).batch(clouds)
    return net(voxels, num_points, coords, len(clouds))


def expected_paper_parameters() -> int:
    """VFE Linear (no bias) + BN, then 3^3 conv kernels (no bias) + BN along
    docs/reference.md#sparse-convolution-table."""
    vfe = sum(i * o + 2 * o for i, o in [(6, 16), (32, 64), (128, 128)])
    convs = [(128, 16), (16, 16), (16, 32), (32, 64), (64, 64), (64, 128), (128, 256), (256, 256), (256, 384)]
    return vfe + sum(27 * i * o + 2 * o for i, o in convs)


def test_paper_stack_layers_and_parameter_count():
    net = VoxelNetwork()
    assert net.input_shape == [110, 110, 110] and net.output_shape == [28, 28, 28] and net.out_channels == 384
    kinds = [(type(m).__name__, m.in_channels, m.out_channels, getattr(m, "stride", 1))
             for m in net.modules() if isinstance(m, (SubMConv3d, SparseConv3d))]
    assert kinds == [
        ("SubMConv3d", 128, 16, 1), ("SubMConv3d", 16, 16, 1),
        ("SparseConv3d", 16, 32, 2), ("SubMConv3d", 32, 64, 1), ("SubMConv3d", 64, 64, 1),
        ("SparseConv3d", 64, 128, 1), ("SubMConv3d", 128, 256, 1), ("SubMConv3d", 256, 256, 1),
        ("SparseConv3d", 256, 384, 2),
    ]
    count = parameter_count(net)
    print(f"\nVXP 3D network (VFE + sparse stack): {count:,} parameters")
    assert count == expected_paper_parameters() == 5_792_896


def test_output_is_a_non_negative_sparse_grid_of_d_channels():
    net = VoxelNetwork(SMALL_GRID, NARROW)
    out = run(net, [cloud(600, 0), cloud(300, 1)])
    assert out.spatial_shape == [6, 6, 6] == net.output_shape and out.batch_size == 2
    assert out.features.shape == (len(out.indices), 6) and (out.features >= 0).all()
    assert set(out.indices[:, 0].tolist()) == {0, 1}
    assert ((out.indices[:, 1:] >= 0) & (out.indices[:, 1:] < 6)).all()


def test_width_config_sets_d_for_a_cpu_preset():
    wide = VoxelNetworkConfig(vfe_channels=(4, 8, 8), conv_input=4, encoder1=(4,), encoder2=(8, 8), encoder3=(8, 8),
                              out_channels=96)
    assert VoxelNetwork(SMALL_GRID, wide).conv_out.conv.out_channels == 96
    with pytest.raises(VxpError, match="positive"):
        VoxelNetworkConfig(out_channels=0)


def test_batched_equals_one_by_one_in_eval_and_scripted_equals_eager():
    net = VoxelNetwork(SMALL_GRID, NARROW).eval()
    clouds = [cloud(500, 2), cloud(400, 3)]
    with torch.no_grad():
        both = run(net, clouds)
        for b, c in enumerate(clouds):
            alone = run(net, [c])
            rows = both.indices[:, 0] == b
            assert torch.equal(both.indices[rows, 1:], alone.indices[:, 1:])
            torch.testing.assert_close(both.features[rows], alone.features)
        scripted = torch.jit.script(net)
        voxels, num_points, coords = Voxelizer(SMALL_GRID).batch(clouds)
        s = scripted(voxels, num_points, coords, 2)
    assert torch.equal(s.indices, both.indices)
    torch.testing.assert_close(s.features, both.features, rtol=0, atol=0)


def test_trains_end_to_end():
    net = VoxelNetwork(SMALL_GRID, NARROW)
    run(net, [cloud(500, 4), cloud(500, 5)]).features.sum().backward()
    assert all(p.grad is not None for p in net.parameters())
    assert net.vfe.layers[0].linear.weight.grad.abs().sum() > 0


def test_empty_batch_gives_no_sites():
    net = VoxelNetwork(SMALL_GRID, NARROW).eval()
    assert run(net, [torch.zeros(0, 3)]).features.shape == (0, 6)
    with pytest.raises(VxpError, match="T x 4"):
        net(torch.zeros(1, 8, 3), torch.ones(1, dtype=torch.long), torch.zeros(1, 3, dtype=torch.long), 1)
