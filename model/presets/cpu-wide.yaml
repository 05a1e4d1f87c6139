# The `cpu` preset with a 4x wider cloud network, for CPU training with a larger time budget than `cpu`'s hour.
# Everything else (image network, voxels, epochs, learning rates, the recalibrated stage-3 bias) is `cpu`'s.
# Chosen on the validation split: it beat all three of `cpu`'s stage-3 seeds in both cross-modal directions, but
# its steps cost too much for `cpu`'s bound of well under an hour (benchmarks/validation.md; step and epoch times
# in benchmarks/training.md, its test-region study in benchmarks/synthetic-cpu-wide.md). Those studies used the
# stride-8 MobileNetV2 image network, `cpu`'s at the time; `cpu` now has the stride-16 one at 40 stage-1 epochs
# (which this preset inherits), untested here.
# Widths: VFE 16-64 (cpu 16-32), encoder2 32-64-64 (cpu 32-32; the paper's own), encoder3 64-64-64 (cpu 32-32;
# the paper 128-256-256; docs/reference.md#sparse-convolution-table): 613k parameters (cpu 155k, paper 5.9M).
extends: cpu
cloud:
  network:
    vfe_channels: [16, 64]
    encoder2: [32, 64, 64]
    encoder3: [64, 64, 64]
