# CPU preset: all three stages on the `small` synthetic town (1,200 samples) on 2 cores. What it changes from
# `paper`, and why (measured on this machine, see benchmarks/synthetic.md):
# - image network: ImageNet MobileNetV2 cut at stride 16 (96 channels, a 10 x 8 local map) at 160 x 128 instead
#   of DINO ViT-S/8 at 224 (no DINO weights offline; ViT-S/8 costs ~0.66 s per image here; the paper's backbone
#   ablation also swapped backbones). The study also trains a from-scratch small ViT for comparison. Stride 16
#   replaced stride 8 (32 channels, 20 x 16) on the validation split (benchmarks/validation.md), both with
#   40 stage-1 epochs and these stages 2/3: 2D-2D R@1 97.6 against 69.2, 2D-3D R@1% 61.8 against 46.7, 3D-2D
#   50.6 against 42.0. Its step costs ~1.3x stride 8's.
# - voxel grid: 0.8 x 0.8 x 0.4 m voxels (a 55^3 grid, output 14^3) instead of 0.4 x 0.4 x 0.2 (110^3, output
#   28^3), and narrow channels (output D = 96, the image network's): a batch of 8 town scans trained in ~1 s
#   instead of ~2.2 s at the paper's voxel size with the same channels, or ~20 s with the paper's channels
#   (measured with the stride-8 image network's D = 32; stage 2 now runs at ~0.7 s per step on 2 threads).
#   Finer voxels are not better here: 0.55 m retrieved worse on the validation split (benchmarks/validation.md).
#   Wider channels are better but too slow for the hour: a 4x wider network (VFE 16-64, encoders 32-64-64 and
#   64-64-64) beat the three preset seeds' cross-modal R@1% there by 1.5 to 6.6 points (the `cpu-wide` preset).
#   These and the stage-2/3 settings below were chosen with the stride-8 image network.
# - epochs: 40 / 8 / 8 instead of 100 / 30 / 30 (a stage-2 or stage-3 epoch over the town's ~1,000 training
#   samples takes ~70-90 s on 2 threads), with the learning rates of stages 1 and 2 raised 10x (chosen when all
#   three schedules were short, and kept since). Stage 1: at stride 8 the validation split chose 100 epochs
#   (2D-2D R@1 / R@1% 68.4/84.9 after 40, 71.7/87.2 after 60, 73.4/88.4 after 80, 73.7/89.6 after 100); stride
#   16 was chosen at 40, which beat stride 8 at 100 there (97.6 against 73.7), and 40 keeps the three stages
#   under the hour (stage 1 1,215 s, all three ~47 min on a 2-core AVX2 AMD EPYC, benchmarks/synthetic.md);
#   longer stride-16 runs are untested. 16 stage-2 epochs were not better than 8.
# - stage 3: the head starts at the least-squares fit to the teacher's descriptors on the stage-2 features
#   (`head: least_squares`; the reference does not say how the new head starts) and the encoder is fine-tuned
#   at the paper's 1e-4. With a random head at 1e-3 the cloud descriptors of the training samples copied their
#   image descriptors with R^2 0.148 (test regions -0.003: no better than the mean); with the fitted head at
#   1e-4, 0.400 (0.172), and 2D-3D R@1% rose from 38.5 to 43.3 (an earlier study; git history of
#   benchmarks/synthetic.md).
# - stage 3 ends with `recalibrate_bias` (not in the reference): the head's bias is shifted by the training
#   samples' mean residual as evaluation computes the descriptors (eval mode, no augmentation). Chosen on the
#   validation split: 2D-3D R@1 / R@1% 21.7/41.3 -> 26.6/44.7, 3D-2D 17.0/37.9 -> 21.9/41.7 (model/train/global_stage.py).
# - precision: fp32, as the paper. `bf16` (autocast of the cloud encoder in stages 2 and 3) makes the encoder's
#   step 1.6x faster on an AMX CPU (benchmarks/training.md), but its one study run retrieved worse across
#   modalities (2D-3D R@1 7.8-9.6 for three stage-3 variants on its stage 2, against 14.9 and 23.1 for two fp32
#   runs that differ only in float rounding); one run per setting cannot settle it, so fp32 stays the default.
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
