"""The baselines' networks: NetVLAD, Cattaneo et al.'s point-cloud student, LIP-Loc's projection head and LiDAR
encoder (model/nets/netvlad.py, cattaneo_network.py, image_network.py, liploc_network.py), on a real KITTI scan where a
scan is needed."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from model.nets.cattaneo_network import CattaneoNetwork, CattaneoNetworkConfig, front_view
from model.nets.image_network import ImageNetworkConfig, ProjectionHead
from model.nets.liploc_network import RangeImageNetworkConfig, build_range_image_network
from model.nets.netvlad import NetVLAD
from model.nets.voxel_network import VoxelNetworkConfig
from model.nets.voxelize import VoxelConfig
from tests.paths import KITTI_OBJECT


def _kitti_scan(frame: int = 0) -> torch.Tensor:
    raw = np.fromfile(KITTI_OBJECT / "velodyne" / f"{frame:06d}.bin", dtype=np.float32).reshape(-1, 4)
    return torch.from_numpy(raw)


def test_netvlad_sums_each_clusters_residuals_then_normalises() -> None:
    torch.manual_seed(0)
    net = NetVLAD(channels=4, clusters=3)
    x = torch.randn(2, 4, 5, 6)
    out = net(x)
    assert out.shape == (2, 12) and torch.allclose(out.norm(dim=1), torch.ones(2))
    # written out: soft assignment per position, weighted residuals per cluster, intra- then global L2 norm
    for b in range(2):
        points = x[b].reshape(4, -1).T  # N x C
        logits = points @ net.assign.weight[:, :, 0, 0].T + net.assign.bias  # N x K
        soft = torch.softmax(logits, dim=1)
        vlad = torch.stack([(soft[:, k:k + 1] * (points - net.centres[k])).sum(0) for k in range(3)])
        vlad = vlad / vlad.norm(dim=1, keepdim=True)
        expected = vlad.flatten() / vlad.flatten().norm()
        assert torch.allclose(out[b], expected, atol=1e-5)


def _small_cattaneo() -> CattaneoNetwork:
    """The student's layout at a size a test affords (1.5 m voxels, narrow widths)."""
    cfg = CattaneoNetworkConfig(
        voxel=VoxelConfig(range_min=(0.0, -24.0, -24.0), range_max=(48.0, 24.0, 24.0), voxel_size=(1.5, 1.5, 1.5)),
        network=VoxelNetworkConfig(vfe_channels=(8, 16), conv_input=8, encoder1=(8,), encoder2=(8,), encoder3=(16,),
                                   out_channels=16),
        front_channels=16, aspp_channels=16, clusters=8, descriptor_dim=32)
    return CattaneoNetwork(cfg)


def test_cattaneo_student_scripts_batches_and_trains_every_parameter() -> None:
    torch.manual_seed(0)
    net = _small_cattaneo()
    scans = [_kitti_scan(0), _kitti_scan(1)]
    net.train()
    descriptors = net(scans)
    assert descriptors.shape == (2, 32) and torch.isfinite(descriptors).all()
    descriptors.sum().backward()
    frozen = [name for name, p in net.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert frozen == []
    net.eval()
    with torch.no_grad():
        batch = net(scans)
        alone = torch.cat([net(scan) for scan in scans])
        scripted = torch.jit.script(net)(scans[0])
    assert torch.allclose(batch, alone, atol=1e-4)  # in eval mode a cloud's descriptor ignores its batch
    assert torch.allclose(scripted, alone[:1], atol=1e-4)


def test_cattaneo_front_view_stacks_the_forward_cells_as_channels() -> None:
    volume = torch.zeros(1, 2, 3, 4, 5)  # B x C x Z x Y x X
    volume[0, 1, 0, 3, 2] = 7.0  # channel 1, the lowest z, the leftmost y (+y is left), x cell 2
    front = front_view(volume)
    assert front.shape == (1, 2 * 5, 3, 4)
    assert float(front[0, 1 * 5 + 2, 2, 0]) == 7.0 and float(front.abs().sum()) == 7.0  # bottom row, left column
    assert CattaneoNetwork().voxel_network.input_shape == [67, 67, 67]  # the paper's grid: 50 m / 0.75 m a side
    with torch.no_grad():  # a cloud with no point in range: an empty volume, still a finite descriptor
        assert torch.isfinite(_small_cattaneo().eval()(torch.tensor([[-30.0, 0.0, 0.0]]))).all()


def test_projection_head_is_a_residual_mlp_under_layer_norm() -> None:
    torch.manual_seed(0)
    head = ProjectionHead(10, 6, dropout=0.1).eval()
    x = torch.randn(4, 10)
    projected = head.projection(x)
    expected = torch.nn.functional.layer_norm(head.fc(torch.nn.functional.gelu(projected)) + projected, (6,),
                                              head.norm.weight, head.norm.bias)
    assert torch.allclose(head(x), expected, atol=1e-6)
    with torch.no_grad():
        head.fc.weight.zero_()
        head.fc.bias.zero_()
    assert torch.allclose(head(x), head.norm(projected), atol=1e-6)  # with the inner layer off: the skip alone


def test_liploc_lidar_encoder_on_a_kitti_scan() -> None:
    torch.manual_seed(0)
    encoder = ImageNetworkConfig(backbone="mobilenet", image_height=64, image_width=160, mobilenet_stride=16,
                                 pool="avg", head="projection", normalize=True)
    net = build_range_image_network(RangeImageNetworkConfig(encoder=encoder)).eval()
    scan = _kitti_scan()
    images = net.images([scan])
    assert images.shape == (1, 3, 64, 160) and float(images.min()) >= 0 and float(images.max()) <= 1
    with torch.no_grad():
        descriptor = net(scan)
        raw = net.embed(images)
        scripted = torch.jit.script(net)(scan)
    assert descriptor.shape == (1, 256) and float(descriptor.norm()) == pytest.approx(1.0, abs=1e-5)
    assert torch.allclose(descriptor, raw / raw.norm(), atol=1e-5)  # retrieval: the training embedding, unit length
    assert torch.allclose(scripted, descriptor, atol=1e-5)
