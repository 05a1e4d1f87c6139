dataset: /tmp/x-dataset
seed: 0
image:
  backbone: mobilenet
  image_height: 48
  image_width: 64
  vit_patch_size: 8
  vit_embed_dim: 384
  vit_depth: 12
  vit_num_heads: 6
  mobilenet_stride: 16
  pretrained: null
  descriptor_dim: 256
cloud:
  voxel:
    range_min:
    - 0.0
    - -22.0
    - -4.0
    range_max:
    - 44.0
    - 22.0
    - 18.0
    voxel_size:
    - 0.8
    - 0.8
    - 0.4
    max_points: 35
    max_voxels: 3000
  network:
    vfe_channels:
    - 8
    - 16
    conv_input: 8
    encoder1:
    - 8
    encoder2:
    - 16
    - 16
    encoder3:
    - 16
    - 16
    out_channels: 96
  projection: perspective
  feature_map:
  - 3
  - 4
  descriptor_dim: 256
  gem_p: 3.0
train_image:
  epochs: 2
  lr: 0.0001
  weight_decay: 1.0e-06
  lr_decay: 0.95
  lr_decay_every: 2
  margin: 0.3
  batch:
    start: 8
    rate: 1.4
    threshold: 0.7
    maximum: 12
  augment:
    brightness: 0.1
    contrast: 0.1
    saturation: 0.1
    hue: 0.1
    rotation_deg: 5.0
    translate: 0.1
train_local:
  epochs: 1
  lr: 0.001
  weight_decay: 1.0e-06
  lr_decay: 0.95
  lr_decay_every: 2
  batch_size: 8
  precision: fp32
train_global:
  epochs: 1
  lr: 0.0001
  weight_decay: 1.0e-06
  lr_decay: 0.95
  lr_decay_every: 2
  batch_size: 8
  init: local
  head: least_squares
  recalibrate_bias: true
  augment:
    translation_m: 1.5
    yaw_deg: 10.0
    pitch_roll_deg: 2.0
    mirror_p: 0.5
  precision: fp32
