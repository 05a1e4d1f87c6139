# LIP-Loc (2024) at the `cpu` preset's sizes (issue 22; the method: model/presets/liploc.yaml). Both encoders are
# `cpu`'s ImageNet MobileNetV2 at stride 16 (no ResNet-50 weights offline, and two ResNet-50s cost too much on 2
# cores), each with average pooling and the projection head. The range image follows the `small` synthetic town's
# LiDAR, as the issue asks (32 beams, +10.67 / -30.67 degrees, 1,024 steps; the field of view widened by half a beam
# spacing so that each beam fills one row): all 32 rows, the middle third (120 degrees) as the authors crop, resized
# to 64 x 224 (the crop's aspect, a 4 x 14 map). Epochs: within `cpu`'s training time on 2 cores. The authors'
# training recipe (cut-outs, AdamW per module, plateau schedule: model/presets/liploc.yaml) is available and not yet
# screened here: this preset keeps Adam with the step decay and no cut-outs.
extends: cpu
method: liploc
image:
  pool: avg
  head: projection
  head_dropout: 0.1
  normalize: true
liploc:
  range_image: {rows: 32, columns: 1024, fov_up_deg: 11.33, fov_down_deg: -31.33, max_range_m: 50.0, crop_rows: 32,
                crop_azimuth_deg: 120.0}
  encoder:
    backbone: mobilenet
    image_height: 64
    image_width: 224
    mobilenet_stride: 16
    pretrained: nets/weights/mobilenetv2_imagenet.pt
    pool: avg
    head: projection
    head_dropout: 0.1
    normalize: true
    descriptor_dim: 256
train_liploc:
  epochs: 20
  lr: 1.0e-4
  batch_size: 32
  temperature: 1.0
