# CPU preset: all three stages on the `small` synthetic town (1,200 samples) on 2 cores, under an hour. What it
# changes from `paper`, and why (the studies behind each choice: benchmarks/validation.md, synthetic-one-town.md, training.md):
# - image network: ImageNet MobileNetV2 cut at stride 16 (96 channels, a 10 x 8 local map) at 160 x 128 instead of
#   DINO ViT-S/8 at 224: no DINO weights offline, and ViT-S/8 is too slow for 2 cores (the paper's backbone ablation
#   also swapped backbones). Stride 16 retrieved better than stride 8 in every mode on the validation split.
# - voxel grid: 0.8 x 0.8 x 0.4 m voxels (a 55^3 grid, output 14^3) instead of 0.4 x 0.4 x 0.2 (110^3, output
#   28^3), and narrow channels (output D = 96, the image network's), so that a stage-2/3 step is affordable on 2
#   cores. Finer voxels retrieved worse on the validation split; a wider network retrieved better but is too slow
#   for the hour (it is the `cpu-wide` preset). These and the stage-2/3 settings below were chosen with the
#   stride-8 image network.
# - epochs: 40 / 8 / 8 instead of 100 / 30 / 30, to keep the three stages under the hour, with the learning rates
#   of stages 1 and 2 raised 10x for the short schedules. At stride 16, 40 stage-1 epochs beat stride 8 at 100;
#   longer stride-16 runs are untested. 16 stage-2 epochs were not better than 8.
# - stage 3: the head starts at the least-squares fit to the teacher's descriptors on the stage-2 features
#   (`head: least_squares`; how the new head starts is not given: docs/reference.md#optimisers) and the encoder is
#   fine-tuned at the paper's 1e-4: a random head's first steps undo what stage 2 taught (model/train/global_stage.py).
# - stage 3 ends with `recalibrate_bias` (not in the paper or its release): the head's bias is shifted by the training
#   samples' mean residual as evaluation computes the descriptors (eval mode, no augmentation), which removes the
#   common offset between cloud and image descriptors that cross-modal retrieval suffers from.
# - precision: fp32, as the paper. `bf16` (autocast of the cloud encoder in stages 2 and 3) makes the encoder's
#   step faster on a CPU with bf16 matrix units, but its one study run retrieved worse across modalities; one run
#   per setting cannot settle it, so fp32 stays the default (benchmarks/training.md).
seed: 0
image:
  backbone: mobilenet
  image_height: 128
  image_width: 160
  mobilenet_stride: 16
  pretrained: nets/weights/mobilenetv2_imagenet.pt  # relative: inside the installed `model` package
  descriptor_dim: 256
cloud:
  voxel:
    voxel_size: [0.8, 0.8, 0.4]
  network:
    vfe_channels: [16, 32]
    conv_input: 16
    encoder1: [16]
    encoder2: [32, 32]
    encoder3: [32, 32]
  projection: perspective
train_image:
  epochs: 40
  lr: 1.0e-4
  batch: {start: 16, rate: 1.4, threshold: 0.7, maximum: 64}
train_local:
  epochs: 8
  lr: 1.0e-3
  precision: fp32
train_global:
  epochs: 8
  lr: 1.0e-4
  head: least_squares
  recalibrate_bias: true
  precision: fp32
