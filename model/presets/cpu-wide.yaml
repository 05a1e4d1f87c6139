# The `cpu` preset with a 4x wider cloud network, for CPU training with a larger time budget than `cpu`'s hour.
# Everything else (image network, voxels, epochs, learning rates, the recalibrated stage-3 bias) is `cpu`'s.
# Chosen on the validation split (benchmarks/validation.md): it beat all three of `cpu`'s stage-3 seeds in both
# cross-modal directions (2D-3D R@1% 46.2 against 41.1-44.7, 3D-2D 48.3 against 41.7-43.9). It costs ~1.5x `cpu`'s
# cloud-network step (2 threads, benchmarks/training.md): stages 2 and 3 took 1,549 s and 1,378 s on the town in one
# run here, so all three stages take over an hour on 2 cores.
# Widths: VFE 16-64 (cpu 16-32), encoder2 32-64-64 (32-32), encoder3 64-64-64 (32-32): the reference's layer count
# in every encoder, at a quarter of its widths from encoder3 on (613k parameters; cpu 155k; paper 5.9M).
extends: cpu
cloud:
  network:
    vfe_channels: [16, 64]
    encoder2: [32, 64, 64]
    encoder3: [64, 64, 64]
