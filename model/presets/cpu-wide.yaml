# The `cpu` preset with a 4x wider cloud network, for CPU training with a larger time budget than `cpu`'s hour.
# Everything else (image network, voxels, epochs, learning rates, the recalibrated stage-3 bias) is `cpu`'s.
# Chosen on the validation split (benchmarks/validation.md): it beat all three of `cpu`'s stage-3 seeds in both
# cross-modal directions (2D-3D R@1% 46.2 against 41.1-44.7, 3D-2D 48.3 against 41.7-43.9). A stage-2 epoch takes
# ~2.1x `cpu`'s (146 and 171 s against 73 and 76 on 2 threads, benchmarks/training.md). Scaling `cpu`'s measured
# stage times (stage 1 ~1,400 s; stages 2 and 3 562 and 570 s before the sparse-convolution change, which made a
# stage-2 epoch 1.4-2.0x faster) gives ~34 minutes for `cpu` and ~47 for this preset (estimates, not runs): past
# `cpu`'s bound of well under an hour. On a slower day here its stages 2 and 3 alone took 1,549 s and 1,378 s.
# These figures, and benchmarks/synthetic-cpu-wide.md, were measured when `cpu` had the stride-8 MobileNetV2 image
# network at 100 stage-1 epochs; `cpu` now has the stride-16 one at 40 (which this preset inherits), untested here.
# Widths: VFE 16-64 (cpu 16-32), encoder2 32-64-64 (cpu 32-32; the reference's own), encoder3 64-64-64 (cpu 32-32;
# the reference 128-256-256): 613k parameters (cpu 155k, paper 5.9M).
extends: cpu
cloud:
  network:
    vfe_channels: [16, 64]
    encoder2: [32, 64, 64]
    encoder3: [64, 64, 64]
