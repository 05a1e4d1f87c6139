# CPU preset: all three stages on the `small` synthetic town on 2 cores. What it changes from `paper`, and why:
# - image network: ImageNet MobileNetV2 cut at stride 8 (32 channels) at 160 x 128 instead of DINO ViT-S/8 at 224
#   (no DINO weights offline; the paper's backbone ablation also swapped backbones). See benchmarks/synthetic.md
#   for the measured comparison with a from-scratch small ViT (preset cpu-vit).
# - voxel network: the paper's grid and layer stack with narrower channels (its output follows the image's D).
# - epochs and learning rates sized for a few thousand steps on a 1,200-sample town.
seed: 0
image:
  backbone: mobilenet
  image_height: 128
  image_width: 160
  mobilenet_stride: 8
  pretrained: ../shared/data/mobilenetv2_imagenet/mobilenetv2_features.pt
  descriptor_dim: 256
cloud:
  network:
    vfe_channels: [16, 32, 64]
    conv_input: 16
    encoder1: [16]
    encoder2: [32, 32, 32]
    encoder3: [64, 64, 64]
  projection: perspective
train_image:
  epochs: 20
  lr: 1.0e-4
  batch: {start: 16, rate: 1.4, threshold: 0.7, maximum: 64}
train_local:
  epochs: 8
  lr: 1.0e-3
train_global:
  epochs: 8
  lr: 1.0e-3
