
import numpy as np
import pytest
import torch

from model.data.format import Calibration
from model.errors import VxpError
from model.nets.projection import OrthoProjection, VoxelPixelProjection, output_voxel_size
from model.nets.sparse_conv import SparseTensor
from model.nets.voxelize import VoxelConfig
from tests.paths import KITTI_OBJECT

KITTI_CALIB = KITTI_OBJECT / "calib/000000.txt"
OUT = [28, 28, 28]
# LiDAR (x forward, y left, z up) -> camera (x right, y down, z forward), camera 0.5 m above the LiDAR
FORWARD = ((0.0, -1.0, 0.0, 0.0), (0.0, 0.0, -1.0, 0.5), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))
CAMERA = Calibration(image_width=400, image_height=300, fx=0.5, fy=0.8, cx=0.5, cy=0.5, lidar_to_camera=FORWARD)


def all_sites(batch: int = 1) -> torch.Tensor:
    grid = torch.stack(torch.meshgrid([torch.arange(28)] * 3, indexing="ij"), dim=-1).reshape(-1, 3)
    return torch.cat([torch.arange(batch).repeat_interleave(len(grid))[:, None], grid.repeat(batch, 1)], dim=1)


def test_output_voxel_size_is_derived_from_the_grids():
    np.testing.assert_allclose(output_voxel_size(VoxelConfig(), OUT), [0.4 * 110 / 28, 0.4 * 110 / 28, 0.2 * 110 / 28])


def test_a_voxel_lands_on_the_hand_computed_pixel():
    # voxel (z, y, x) = (6, 10, 5): centre x = 5.5 * 1.5714 = 8.642857, y = 10.5 * 1.5714 - 22 = -5.5,
    # z = 6.5 * 0.7857 - 4 = 1.107143 m; camera (5.5, -0.607143, 8.642857); on a 30 x 40 map
    # u = (0.5 * 5.5 / 8.642857 + 0.5) * 40 = 32.73, v = (0.8 * -0.607143 / 8.642857 + 0.5) * 30 = 13.31
    projection = VoxelPixelProjection(CAMERA, VoxelConfig(), OUT)
    p = projection.project(torch.tensor([[0, 6, 10, 5]]), height=30, width=40)
    assert (p.batch.tolist(), p.v.tolist(), p.u.tolist(), p.voxel.tolist()) == ([0], [13], [32], [0])
    assert p.depth.item() == pytest.approx(8.642857, abs=1e-5)


def test_voxels_behind_the_camera_or_outside_the_map_are_dropped():
    backward = tuple(tuple(-v if i in (0, 2) and j < 3 else v for j, v in enumerate(row))
                     for i, row in enumerate(FORWARD))
    behind = Calibration(400, 300, 0.5, 0.8, 0.5, 0.5, backward)  # looks along -x: the whole crop is behind it
    assert len(VoxelPixelProjection(behind, VoxelConfig(), OUT).project(all_sites(), 28, 28).voxel) == 0
    p = VoxelPixelProjection(CAMERA, VoxelConfig(), OUT).project(all_sites(), 12, 40)
    assert 0 < len(p.voxel) < 28**3
    assert (p.depth > 0).all() and p.v.max() < 12 and p.u.max() < 40 and p.v.min() >= 0 and p.u.min() >= 0


def test_agrees_with_calibration_project_on_the_kitti_frame():
    from model.convert.kitti import camera2_calibration, object_lidar_to_camera2, parse_calib

    raw = parse_calib(KITTI_CALIB)
    calibration = camera2_calibration(raw, object_lidar_to_camera2(raw, KITTI_CALIB), 1242, 375, KITTI_CALIB)
    projection = VoxelPixelProjection(calibration, VoxelConfig(), OUT)
    sites = all_sites()
    for height, width in ((28, 28), (47, 155)):
        p = projection.project(sites, height, width)
        uv, depth, inside = calibration.project(projection.voxel_centres(sites).double().numpy(), width, height)
        # float32 (ours) vs float64 (theirs): ignore the few voxels within 1e-3 px of a pixel border
        clear = np.abs(uv - np.round(uv)).min(axis=1) > 1e-3
        ours = np.zeros(len(sites), bool)
        ours[p.voxel.numpy()] = True
        np.testing.assert_array_equal(ours[clear], inside[clear])
        kept = p.voxel.numpy()
        sure = clear[kept]
        np.testing.assert_array_equal(p.u.numpy()[sure], np.floor(uv[kept, 0])[sure])
        np.testing.assert_array_equal(p.v.numpy()[sure], np.floor(uv[kept, 1])[sure])
        np.testing.assert_allclose(p.depth.numpy(), depth[kept], rtol=1e-5, atol=1e-4)


def test_per_sample_cameras_override_the_baked_one():
    projection = VoxelPixelProjection(CAMERA, VoxelConfig(), OUT)
    sites = all_sites(batch=2)
    baked = projection.project(sites, 28, 28)
    same = projection.project(sites, 28, 28, torch.tensor([FORWARD, FORWARD]), torch.tensor([[0.5, 0.8, 0.5, 0.5]] * 2))
    assert all(torch.equal(a, b) for a, b in zip(baked, same))
    wide = projection.project(sites, 28, 28, torch.tensor([FORWARD, FORWARD]),
                              torch.tensor([[0.5, 0.8, 0.5, 0.5], [0.25, 0.4, 0.5, 0.5]]))
    first_b, first_w = baked.batch == 0, wide.batch == 0
    assert torch.equal(baked.u[first_b], wide.u[first_w]) and torch.equal(baked.v[first_b], wide.v[first_w])
    assert (wide.batch == 1).sum() > (baked.batch == 1).sum()  # half the focal length sees more voxels
    with pytest.raises(VxpError, match="B x 4 x 4"):
        projection.project(sites, 28, 28, torch.eye(4))
    with pytest.raises(VxpError, match="B x 4"):
        projection.project(sites, 28, 28, None, torch.ones(2, 3))


def test_forward_gathers_the_features_and_scripts():
    projection = VoxelPixelProjection(CAMERA, VoxelConfig(), OUT)
    sites = all_sites()[::7]
    x = SparseTensor(torch.rand(len(sites), 5), sites, OUT, 1)
    out = projection(x, 20, 30)
    p = projection.project(sites, 20, 30)
    assert torch.equal(out.features, x.features[p.voxel]) and torch.equal(out.u, p.u)
    scripted = torch.jit.script(projection)
    assert torch.equal(scripted.lidar_to_camera, torch.tensor(FORWARD, dtype=torch.float32))  # baked buffer
    assert all(torch.equal(a, b) for a, b in zip(scripted(x, 20, 30), out))
    with pytest.raises(VxpError, match="1 x 1"):
        projection.project(sites, 0, 30)


def test_ortho_vxp_max_pools_along_x_onto_the_image_orientation():
    ortho = OrthoProjection(VoxelConfig(), OUT)
    # two voxels in the column (b 0, z 3, y 5) at x 9 and x 2, one voxel in batch 1 at (z 0, y 27, x 27)
    indices = torch.tensor([[0, 3, 5, 9], [0, 3, 5, 2], [1, 0, 27, 27]])
    features = torch.tensor([[1.0, 4.0], [3.0, 2.0], [5.0, 6.0]])
    out = ortho(SparseTensor(features, indices, OUT, 2), 28, 28)
    assert out.batch.tolist() == [0, 1]
    assert out.v.tolist() == [27 - 3, 27] and out.u.tolist() == [27 - 5, 0]  # row 0 = top (high z), col 0 = left (+y)
    assert out.features.tolist() == [[3.0, 4.0], [5.0, 6.0]]  # max over the column
    vx = 0.4 * 110 / 28
    np.testing.assert_allclose(out.depth.numpy(), [2.5 * vx, 27.5 * vx], rtol=1e-6)  # the nearest voxel's x
    bigger = ortho(SparseTensor(features, indices, OUT, 2), 56, 84)  # nearest-neighbour upsampling: 2 x 3 pixels
    assert (bigger.batch == 0).sum() == 6 and (bigger.batch == 1).sum() == 6
    scripted = torch.jit.script(ortho)
    assert all(torch.equal(a, b) for a, b in zip(scripted(SparseTensor(features, indices, OUT, 2), 56, 84), bigger))
