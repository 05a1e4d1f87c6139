# Cattaneo et al. (2020) at the `cpu` preset's sizes (issue 22; the method: model/presets/cattaneo.yaml). The
# teacher is `cpu`'s image network (ImageNet MobileNetV2 at stride 16 + GeM + Linear, batch-hard triplet): VGG16
# has no offline weights and costs too much on 2 cores, so on the CPU Cattaneo's teacher and VXP's image network
# are the same recipe (a study may train it once for both). The student keeps the paper's grid (0.75 m, x [0, 50],
# y and z [-25, 25]), ASPP rates and 64 NetVLAD clusters, with `cpu`'s narrow widths. It trains from scratch,
# as stage 2 does in `cpu`, at stage 2's learning rate; without VXP's additions to stage 3 (least-squares head,
# bias recalibration).
extends: cpu
method: cattaneo
cattaneo:
  voxel:
    range_min: [0.0, -25.0, -25.0]
    range_max: [50.0, 25.0, 25.0]
    voxel_size: [0.75, 0.75, 0.75]
  network:
    vfe_channels: [16, 32]
    conv_input: 16
    encoder1: [16]
    encoder2: [32, 32]
    encoder3: [32, 32]
    out_channels: 32
  front_channels: 64
  aspp_rates: [6, 12, 18]
  aspp_channels: 64
  clusters: 64
  descriptor_dim: 256
train_global:
  lr: 1.0e-3
  init: scratch
  head: random
  recalibrate_bias: false
  contrast: 0.0
