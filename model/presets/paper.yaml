# The paper's values (from the paper and its authors' release, docs/reference.md). Every field is written out so
# this file is the protocol at a glance; the cloud network's output channels and feature-map size follow the image
# network.
seed: 0
image:
  backbone: vit            # DINO ViT-S/8
  image_height: 224
  image_width: 224
  vit_patch_size: 8
  vit_embed_dim: 384
  vit_depth: 12
  vit_num_heads: 6
  pretrained: null         # path to dino_deitsmall8_pretrain.pth (cannot be downloaded here)
  descriptor_dim: 256
cloud:
  voxel:
    range_min: [0.0, -22.0, -4.0]
    range_max: [44.0, 22.0, 18.0]
    voxel_size: [0.4, 0.4, 0.2]
    max_points: 35
    max_voxels: 10000
  network:
    vfe_channels: [16, 64, 128]
    conv_input: 16
    encoder1: [16]
    encoder2: [32, 64, 64]
    encoder3: [128, 256, 256]
  projection: perspective
  descriptor_dim: 256
  gem_p: 3.0
train_image:
  epochs: 100
  lr: 1.0e-5
  weight_decay: 1.0e-6
  lr_decay: 0.95
  lr_decay_every: 2
  margin: 0.3
  batch: {start: 16, rate: 1.4, threshold: 0.7, maximum: 256}   # Oxford; KITTI and ViViD++ use rate 1.2
  augment: {brightness: 0.1, contrast: 0.1, saturation: 0.1, hue: 0.1, rotation_deg: 5.0, translate: 0.1}
train_local:
  epochs: 30
  lr: 1.0e-4
  weight_decay: 1.0e-6
  lr_decay: 0.95
  lr_decay_every: 2
  batch_size: 8
  precision: fp32
train_global:
  epochs: 30
  lr: 1.0e-4
  weight_decay: 1.0e-6
  lr_decay: 0.95
  lr_decay_every: 2
  batch_size: 8
  init: local
  precision: fp32
  augment: {translation_m: 1.5, yaw_deg: 10.0, pitch_roll_deg: 2.0, mirror_p: 0.5}
