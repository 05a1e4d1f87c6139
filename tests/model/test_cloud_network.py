
import pytest
import torch

from model.data.format import Calibration, load_cloud
from model.errors import VxpError
from model.nets.cloud_network import CloudNetwork, CloudNetworkConfig
from model.nets.voxel_network import VoxelNetworkConfig
from model.nets.voxelize import VoxelConfig
from model.train.run_config import GlobalTrainConfig, LocalTrainConfig
from model.train.runner import autocast
from tests.paths import KITTI_OBJECT

FORWARD = ((0.0, -1.0, 0.0, 0.0), (0.0, 0.0, -1.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))
CAMERA = Calibration(image_width=320, image_height=240, fx=0.6, fy=0.8, cx=0.5, cy=0.5, lidar_to_camera=FORWARD)
SMALL = CloudNetworkConfig(
    voxel=VoxelConfig(range_min=(0.0, -4.4, -2.2), range_max=(8.8, 4.4, 2.2), voxel_size=(0.4, 0.4, 0.2), max_points=8,
                      max_voxels=2000),
    network=VoxelNetworkConfig(vfe_channels=(4, 8, 8), conv_input=4, encoder1=(4,), encoder2=(8, 8), encoder3=(8, 8),
                               out_channels=6),
    feature_map=(5, 7),
    descriptor_dim=16,
)


def cloud(n: int, seed: int, columns: int = 4) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    xyz = torch.rand(n, 3, generator=g) * torch.tensor([8.8, 8.8, 4.4]) - torch.tensor([0.0, 4.4, 2.2])
    return torch.cat([xyz, torch.rand(n, columns - 3, generator=g)], dim=1)


def small(projection: str = "perspective") -> CloudNetwork:
    torch.manual_seed(0)
    return CloudNetwork(CAMERA, CloudNetworkConfig(**{**SMALL.__dict__, "projection": projection})).eval()


@pytest.mark.parametrize("projection", ["perspective", "ortho"])
def test_descriptor_shapes_and_input_forms(projection):
    net = small(projection)
    a, b = cloud(600, 1), cloud(500, 2)
    with torch.no_grad():
        batch = net([a, b])
        assert batch.shape == (2, 16) and torch.isfinite(batch).all()
        torch.testing.assert_close(net(a), batch[:1])  # one cloud = a batch of one; samples are independent
        torch.testing.assert_close(net(a[:, :3]), net(a))  # N x 3 and N x 4 give the same (VFE uses xyz)
    with pytest.raises(VxpError, match="N x 3 or N x 4"):
        net(torch.zeros(10, 5))
    with pytest.raises(VxpError, match="at least one"):
        net([])


def test_local_features_are_the_projected_voxels_inside_the_map():
    net = small()
    with torch.no_grad():
        out = net.local_features([cloud(600, 3), cloud(600, 4)])
        encoded = net.encode([cloud(600, 3), cloud(600, 4)])
    assert out.features.shape[1] == 6 and 0 < len(out.features) <= len(encoded.features)
    assert (out.v >= 0).all() and (out.v < 5).all() and (out.u >= 0).all() and (out.u < 7).all()
    assert (out.depth > 0).all() and set(out.batch.tolist()) == {0, 1}


def test_a_cloud_with_no_voxel_in_the_image_gets_the_head_bias():
    net = small()
    with torch.no_grad():
        out = net([torch.zeros(0, 3), torch.tensor([[-5.0, 0.0, 0.0], [float("nan"), 1.0, 1.0]]), cloud(400, 5)])
    torch.testing.assert_close(out[0], net.head.bias)
    torch.testing.assert_close(out[1], net.head.bias)
    assert not torch.allclose(out[2], net.head.bias)


def test_training_reaches_every_parameter_including_gem_p():
    net = small().train()
    net([cloud(600, 6), cloud(600, 7)]).square().sum().backward()
    assert net.gem.p.grad is not None and net.gem.p.grad.abs() > 0
    assert net.voxel_network.vfe.layers[0].linear.weight.grad.abs().sum() > 0


@pytest.mark.parametrize("projection", ["perspective", "ortho"])
def test_scripted_module_saves_loads_and_matches_eager(projection, tmp_path):
    net = small(projection)
    clouds = [cloud(600, 8), cloud(300, 9)]
    path = tmp_path / "cloud_encoder.pt"
    torch.jit.save(torch.jit.script(net), str(path))
    loaded = torch.jit.load(str(path))
    with torch.no_grad():
        torch.testing.assert_close(loaded(clouds), net(clouds), rtol=0, atol=0)
        torch.testing.assert_close(loaded(clouds[0]), net(clouds[0]), rtol=0, atol=0)
        expected, got = net.local_features(clouds), loaded.local_features(clouds)
    assert all(torch.equal(a, b) for a, b in zip(expected, got))
    if projection == "perspective":
        assert torch.equal(loaded.projection.lidar_to_camera, torch.tensor(FORWARD, dtype=torch.float32))


def test_config_validation():
    with pytest.raises(VxpError, match="projection"):
        CloudNetworkConfig(projection="fisheye")
    with pytest.raises(VxpError, match="feature_map"):
        CloudNetworkConfig(feature_map=(0, 28))


def test_paper_network_on_a_real_kitti_scan_scripted_equals_eager():
    from model.convert.kitti import camera2_calibration, object_lidar_to_camera2, parse_calib

    calib_path = KITTI_OBJECT / "calib/000000.txt"
    raw = parse_calib(calib_path)
    calibration = camera2_calibration(raw, object_lidar_to_camera2(raw, calib_path), 1242, 375, calib_path)
    torch.manual_seed(0)
    net = CloudNetwork(calibration).eval()
    scan = torch.from_numpy(load_cloud(KITTI_OBJECT / "velodyne/000000.bin"))
    with torch.no_grad():
        eager = net(scan)
        scripted = torch.jit.script(net)(scan)
    assert eager.shape == (1, 256) and torch.isfinite(eager).all()
    assert not torch.allclose(eager[0], net.head.bias)  # voxels were pooled: the camera sees the scan
    torch.testing.assert_close(scripted, eager, rtol=1e-5, atol=1e-6)


def test_paper_student_parameter_count():
    """The paper's 5.9M: VFE + sparse stack (5,792,896) + GeM p (1) + Linear(384, 256) (98,560)."""
    from model.nets.voxel_network import parameter_count

    count = parameter_count(CloudNetwork(CAMERA))
    print(f"\nVXP point-cloud network (stage 3 student): {count:,} parameters")
    assert count == 5_792_896 + 1 + 384 * 256 + 256 == 5_891_457


def test_bf16_autocast_keeps_the_projection_exact_and_hands_on_fp32_features():
    """Stages 2 and 3 may run the forward in bf16 autocast: the GEMMs go bf16, the camera geometry must not."""
    net = small()
    clouds = [cloud(600, 3), cloud(600, 4)]
    with torch.no_grad():
        full = net.local_features(clouds)
        with autocast("bf16"):
            mixed = net.local_features(clouds)
            encoded = net.encode(clouds)
        descriptor = net.describe(net.project(encoded), 2)  # stage 3: the head after the autocast, in fp32
    assert mixed.features.dtype == encoded.features.dtype == descriptor.dtype == torch.float32
    torch.testing.assert_close(descriptor, net(clouds), rtol=0.05, atol=0.05)
    pairs = ((full.batch, mixed.batch), (full.v, mixed.v), (full.u, mixed.u), (full.depth, mixed.depth))
    for exact, under_autocast in pairs:
        assert torch.equal(exact, under_autocast)
    assert not torch.equal(mixed.features, full.features)  # the GEMMs did run in bf16
    torch.testing.assert_close(mixed.features, full.features, rtol=0.05, atol=0.05)


def test_stage_precision_is_checked():
    with pytest.raises(VxpError, match=r"train_local\.precision must be one of fp32, bf16, fp16"):
        LocalTrainConfig(precision="fp8")
    with pytest.raises(VxpError, match=r"train_global\.precision"):
        GlobalTrainConfig(precision="half")
    with pytest.raises(VxpError, match=r"train_global\.sparse_backend must be one of torch, spconv"):
        GlobalTrainConfig(sparse_backend="minkowski")


def test_stage_three_contrast_settings_are_checked():
    with pytest.raises(VxpError, match=r"train_global\.contrast must be >= 0"):
        GlobalTrainConfig(contrast=-0.1)
    with pytest.raises(VxpError, match="contrast_temperature > 0"):
        GlobalTrainConfig(contrast=0.1, contrast_temperature=0.0)
