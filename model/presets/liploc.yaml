# LIP-Loc (Shubodh et al., 2024), the baseline (issue 22): a CLIP-style pair of encoders, each a ResNet-50 (from a
# local file) with average pooling and a projection head (Linear, GELU, Linear, dropout 0.1, residual, LayerNorm) to
# 256, trained together with the CLIP loss on batches of image-scan pairs, only the same timestamp a positive. The
# LiDAR input is the range image of the authors' KITTI setting: 64 x 900, +3 / -25 degrees, 50 m, cropped to the
# top 32 rows and the middle third (120 degrees) for the camera's view, as 3 channels, resized to 224 x 224. The
# paper gives no batch, learning rate or epochs (docs/reference.md#lip-loc); the training recipe is the authors'
# public code's, as issue 35 read it: random rectangular cut-outs with p = 0.9 on both inputs (their scale and ratio torchvision
# RandomErasing's defaults), AdamW with the camera encoder's backbone at 1e-5, the LiDAR encoder's at 1e-4 and the
# projection heads at 1e-3, weight decay 1e-3, and a plateau schedule (its factor and patience torch's defaults,
# on the training loss: this stage has no validation loss). Batch 32 and 30 epochs are this project's choice.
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
  optimizer: adamw
  lr_image_encoder: 1.0e-5
  lr_cloud_encoder: 1.0e-4
  lr_heads: 1.0e-3
  weight_decay: 1.0e-3
  schedule: plateau
  plateau_factor: 0.1
  plateau_patience: 10
  cutout: {p: 0.9, scale: [0.02, 0.33], ratio: [0.3, 3.3]}
  batch_size: 32
  temperature: 1.0
