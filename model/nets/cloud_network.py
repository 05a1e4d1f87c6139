"""The VXP point-cloud network (the "student" of stages 2 and 3).

    points -> range crop + voxelisation -> VFE -> sparse 3D convolutions -> V_out (sparse 28^3, D channels)
    stage 2 (`local_features`): V_out projected onto the image feature map (Voxel-Pixel projection, paper eq. 3,
             or Ortho-VXP) -> per projected voxel: feature, pixel, depth, for the local loss (eq. 4)
    stage 3 (`forward`): GeM over the projected voxels of each cloud -> Linear(D, 256), the global descriptor (eq. 5)
             (not normalised; retrieval uses Euclidean distance)
The whole module compiles with torch.jit.script, the camera model baked in as buffers, so the exported
`cloud_encoder.pt` maps a raw N x 3 | N x 4 LiDAR cloud to its descriptor with no outside preprocessing.
A cloud with no voxel inside the image pools to zeros and gets the head's bias as its descriptor.
"""

from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

from model.data.format import Calibration
from model.errors import VxpError
from model.nets.gem import GeM
from model.nets.projection import OrthoProjection, PixelFeatures, VoxelPixelProjection
from model.nets.sparse_conv import SparseTensor, with_features
from model.nets.voxel_network import VoxelNetwork, VoxelNetworkConfig
from model.nets.voxelize import VoxelConfig, Voxelizer, as_cloud_list

PROJECTIONS = ("perspective", "ortho")


@dataclass(frozen=True)
class CloudNetworkConfig:
    voxel: VoxelConfig = field(default_factory=VoxelConfig)
    network: VoxelNetworkConfig = field(default_factory=VoxelNetworkConfig)
    projection: str = "perspective"  # "perspective" (VXP) or "ortho" (the Ortho-VXP ablation)
    feature_map: tuple[int, int] = (28, 28)  # h, w of the image network's local feature map
    descriptor_dim: int = 256
    gem_p: float = 3.0

    def __post_init__(self) -> None:
        if self.projection not in PROJECTIONS:
            raise VxpError(f"CloudNetworkConfig.projection must be one of {', '.join(PROJECTIONS)},"
                           f" got {self.projection!r}")
        if len(self.feature_map) != 2 or min(self.feature_map) < 1:
            raise VxpError(f"CloudNetworkConfig.feature_map must be (height, width) >= 1, got {self.feature_map!r}")
        if self.descriptor_dim < 1:
            raise VxpError(f"CloudNetworkConfig.descriptor_dim must be positive, got {self.descriptor_dim}")


class CloudNetwork(nn.Module):
    def __init__(self, calibration: Calibration, config: CloudNetworkConfig = CloudNetworkConfig(),
                 sparse_backend: str = "torch"):
        """sparse_backend "spconv" trains with spconv (model/nets/voxel_network.py SPARSE_BACKENDS); its state_dict
        loads into a "torch" network, the one that scripts for export. It is no part of the config, so a
        checkpoint's config is the same whichever backend trained it."""
        super().__init__()
        self.voxelizer = Voxelizer(config.voxel)
        self.voxel_network = VoxelNetwork(config.voxel, config.network, sparse_backend)
        output_shape = self.voxel_network.output_shape
        if config.projection == "perspective":
            self.projection = VoxelPixelProjection(calibration, config.voxel, output_shape)
        else:
            self.projection = OrthoProjection(config.voxel, output_shape)
        self.map_height = int(config.feature_map[0])
        self.map_width = int(config.feature_map[1])
        self.gem = GeM(p=config.gem_p)
        self.head = nn.Linear(config.network.out_channels, config.descriptor_dim)

    def encode(self, clouds: Tensor | list[Tensor]) -> SparseTensor:
        """V_out (paper eq. 2) for one cloud or a list of clouds (N_i x 3 | N_i x 4, LiDAR frame, metres), fp32
        features. The training stages may run this part alone in bf16 autocast (model/train/runner.py)."""
        return self._encode(as_cloud_list(clouds))

    @torch.jit.export
    def project(self, encoded: SparseTensor, lidar_to_camera: Tensor | None = None,
                intrinsics: Tensor | None = None) -> PixelFeatures:
        """V_out -> M_V, the projected voxel features on the feature_map grid (see local_features)."""
        return self.projection(encoded, self.map_height, self.map_width, lidar_to_camera, intrinsics)

    @torch.jit.export
    def describe(self, projected: PixelFeatures, batch_size: int) -> Tensor:
        """M_V -> batch_size x descriptor_dim global descriptors (GeM over each sample's projected voxels, FC)."""
        return self.head(self.gem.pool_segments(projected.features, projected.batch, batch_size))

    @torch.jit.export
    def describe_encoded(self, encoded: SparseTensor, batch_size: int) -> Tensor:
        """V_out -> batch_size x descriptor_dim (projection, then `describe`): stage 3's path, shared with the
        baselines' cloud networks."""
        return self.describe(self.project(encoded, None, None), batch_size)

    @torch.jit.export
    def local_features(
        self,
        clouds: Tensor | list[Tensor],
        lidar_to_camera: Tensor | None = None,
        intrinsics: Tensor | None = None,
    ) -> PixelFeatures:
        """Stage 2: the projected voxel feature map M_V on the feature_map grid (optional per-sample cameras:
        lidar_to_camera B x 4 x 4, intrinsics B x 4 normalised fx, fy, cx, cy)."""
        return self.project(self.encode(clouds), lidar_to_camera, intrinsics)

    def forward(
        self,
        clouds: Tensor | list[Tensor],
        lidar_to_camera: Tensor | None = None,
        intrinsics: Tensor | None = None,
    ) -> Tensor:
        """Stage 3: B x descriptor_dim global descriptors (B = 1 for a single cloud)."""
        batch = as_cloud_list(clouds)
        return self.describe(self.project(self._encode(batch), lidar_to_camera, intrinsics), len(batch))

    def voxelize(self, clouds: list[Tensor]) -> tuple[Tensor, Tensor, Tensor]:
        """The voxeliser alone (voxels, num_points, coords with the batch column), on the clouds' device: the
        training input pipeline runs it on the CPU ahead of the step (model/data/pipeline.py)."""
        return self.voxelizer.batch(as_cloud_list(clouds))

    def encode_voxels(self, voxels: Tensor, num_points: Tensor, coords: Tensor, batch_size: int) -> SparseTensor:
        """V_out from the voxeliser's output, which must be on the network's device."""
        x = self.voxel_network(voxels, num_points, coords, batch_size)
        # Under a training stage's low-precision autocast the features come out bf16 / fp16; what follows them is
        # fp32 (a no-op in fp32).
        return with_features(x, x.features.float())

    def _encode(self, batch: list[Tensor]) -> SparseTensor:
        voxels, num_points, coords = self.voxelizer.batch(batch)
        return self.encode_voxels(voxels, num_points, coords, len(batch))

