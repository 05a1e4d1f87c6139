import pytest
import torch

from model.errors import VxpError
from model.nets.vfe import VFE
from model.nets.voxelize import VoxelConfig, Voxelizer

SMALL = VoxelConfig(range_min=(0.0, -2.0, -1.0), range_max=(4.0, 2.0, 1.0), voxel_size=(1.0, 1.0, 0.5), max_points=5,
                    max_voxels=100)


def cloud(n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, 3, generator=g) * torch.tensor([4.0, 4.0, 2.0]) - torch.tensor([0.0, 2.0, 1.0])


def randomise_norms(vfe: VFE, seed: int) -> VFE:
    g = torch.Generator().manual_seed(seed)
    for layer in vfe.layers:
        layer.norm.running_mean.copy_(torch.randn(layer.norm.num_features, generator=g) * 0.1)
        layer.norm.running_var.copy_(torch.rand(layer.norm.num_features, generator=g) + 0.5)
        layer.norm.weight.data.copy_(torch.rand(layer.norm.num_features, generator=g) + 0.5)
        layer.norm.bias.data.copy_(torch.randn(layer.norm.num_features, generator=g) * 0.1)
    return vfe.eval()


def reference_vfe(vfe: VFE, voxels, num_points, coords, config: VoxelConfig) -> torch.Tensor:
    """Per voxel, the VoxelNet recipe on its real points only, written out directly."""
    size, low = torch.tensor(config.voxel_size), torch.tensor(config.range_min)
    out = []
    for v in range(voxels.shape[0]):
        points = voxels[v, : num_points[v], :3]
        centre = coords[v, -3:].flip(0).float() * size + size / 2 + low
        f = torch.cat([points, points - centre], dim=1)
        for layer in vfe.layers:
            n = layer.norm
            x = torch.relu((f @ layer.linear.weight.T - n.running_mean) / torch.sqrt(n.running_var + n.eps) * n.weight
                           + n.bias)
            f = (torch.cat([x, x.max(0, keepdim=True).values.expand_as(x)], dim=1) if layer.concat_max
                 else x.max(0).values)
        out.append(f)
    return torch.stack(out)


def test_paper_layer_widths_and_batchnorm_settings():
    vfe = VFE()
    assert [tuple(layer.linear.weight.shape) for layer in vfe.layers] == [(16, 6), (64, 32), (128, 128)]
    assert all(layer.norm.eps == 1e-3 and layer.norm.momentum == 0.01 for layer in vfe.layers)
    assert [layer.concat_max for layer in vfe.layers] == [True, True, False] and vfe.out_channels == 128


def test_matches_the_per_voxel_recipe():
    voxels, num_points, coords = Voxelizer(SMALL)(cloud(300, 0))
    vfe = randomise_norms(VFE(SMALL, (8, 16, 12)), 1)
    with torch.no_grad():
        torch.testing.assert_close(vfe(voxels, num_points, coords),
                                   reference_vfe(vfe, voxels, num_points, coords, SMALL))


def test_padded_points_are_masked_out_in_training_and_eval():
    voxels, num_points, coords = Voxelizer(SMALL)(cloud(300, 2))
    wider = torch.randn(voxels.shape[0], voxels.shape[1] + 4, 3) * 100  # garbage in every padded slot
    real = torch.arange(voxels.shape[1])[None, :] < num_points[:, None]
    wider[:, : voxels.shape[1]][real] = voxels[real]
    for train in (True, False):
        vfe = VFE(SMALL, (8, 16, 12)).train(train)
        a = vfe(voxels, num_points, coords)
        b = vfe(wider, num_points, coords)
        torch.testing.assert_close(a, b)


def test_voxel_centre_offset_uses_the_voxel_centre():
    vfe = VFE()
    centres = vfe._voxel_centres(torch.tensor([[0, 0, 0], [109, 109, 109]]), torch.float32)
    torch.testing.assert_close(centres, torch.tensor([[0.2, -21.8, -3.9], [43.8, 21.8, 17.9]]))


def test_scripted_equals_eager_accepts_a_batch_column_and_empty_input():
    voxelizer = Voxelizer(SMALL)
    voxels, num_points, coords = voxelizer.batch([cloud(200, 3), cloud(150, 4)])
    vfe = randomise_norms(VFE(SMALL, (8, 16, 12)), 5)
    scripted = torch.jit.script(vfe)
    with torch.no_grad():
        torch.testing.assert_close(scripted(voxels, num_points, coords), vfe(voxels, num_points, coords),
                                   rtol=0, atol=0)
    empty = scripted(voxels[:0], num_points[:0], coords[:0])
    assert empty.shape == (0, 12)


def test_gradients_reach_every_layer():
    voxels, num_points, coords = Voxelizer(SMALL)(cloud(300, 6))
    vfe = VFE(SMALL, (8, 16, 12))
    vfe(voxels, num_points, coords).sum().backward()
    assert all(layer.linear.weight.grad is not None and layer.linear.weight.grad.abs().sum() > 0
               for layer in vfe.layers)


def test_bad_shapes_raise():
    with pytest.raises(VxpError, match="T x M x C"):
        VFE()(torch.zeros(4, 3), torch.ones(4, dtype=torch.long), torch.zeros(4, 3, dtype=torch.long))
    with pytest.raises(VxpError, match="channels"):
        VFE(channels=())
