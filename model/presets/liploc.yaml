# LIP-Loc (Shubodh et al., 2024), the baseline (issue 22): a CLIP-style pair of encoders, each a ResNet-50 (from a
# local file) with average pooling and a projection head (Linear, GELU, Linear, dropout 0.1, residual, LayerNorm) to
# 256, trained together with the CLIP loss on batches of image-scan pairs, only the same timestamp a positive. The
# LiDAR input is the range image of the authors' KITTI setting: 64 x 900, +3 / -25 degrees, 50 m, cropped to the
# top 32 rows and the middle third (120 degrees) for the camera's view, as 3 channels, resized to 224 x 224. The
# batch, learning rate and epochs are not given (docs/reference.md#lip-loc): these are the CLIP recipe LIP-Loc builds
# on (batch 32, Adam 1e-4).
extends: paper
method: liploc
image:
  backbone: resnet50
  image_height: 224
  image_width: 224
  pretrained: null         # path to torchvision's ImageNet resnet50 weights (cannot be downloaded here)
  pool: avg
  head: projection
  head_dropout: 0.1
  normalize: true
liploc:
  range_image: {rows: 64, columns: 900, fov_up_deg: 3.0, fov_down_deg: -25.0, max_range_m: 50.0, crop_rows: 32,
                crop_azimuth_deg: 120.0}
  encoder:
    backbone: resnet50
    image_height: 224
    image_width: 224
    pretrained: null       # the same ResNet-50 weights file
    pool: avg
    head: projection
    head_dropout: 0.1
    normalize: true
    descriptor_dim: 256
train_liploc:
  epochs: 30
  lr: 1.0e-4
  weight_decay: 1.0e-6
  lr_decay: 0.95
  lr_decay_every: 2
  batch_size: 32
  temperature: 1.0
