# Cattaneo et al., "Global visual localization in LiDAR-maps through shared 2D-3D embedding space" (ICRA 2020), the
# baseline as the VXP paper re-implemented it (issue 22): a VGG16 image teacher (GeM, FC 512 -> 256, batch-hard
# triplet, margin 0.3: the image stage, with VXP's stage-1 schedule) and a point-cloud student (0.75 m voxels in
# x [0, 50], y and z [-25, 25]; VFE 32 / 128; sparse 3D encoder; a front view; ASPP rates 6 / 12 / 18; NetVLAD with
# 64 clusters; 256) that regresses the teacher's descriptor with Smooth L1 (the global stage, from scratch).
extends: paper
method: cattaneo
image:
  backbone: vgg16
  pretrained: null         # path to torchvision's ImageNet vgg16 weights (vgg16-397923af.pth; cannot be downloaded here)
cattaneo:
  voxel:
    range_min: [0.0, -25.0, -25.0]
    range_max: [50.0, 25.0, 25.0]
    voxel_size: [0.75, 0.75, 0.75]
  network:
    vfe_channels: [32, 128]
    conv_input: 16
    encoder1: [16]
    encoder2: [32, 64]
    encoder3: [64, 64]
    out_channels: 64
  front_channels: 128
  aspp_rates: [6, 12, 18]
  aspp_channels: 128
  clusters: 64
  descriptor_dim: 256
train_global:
  init: scratch
  head: random
