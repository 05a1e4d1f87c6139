# The `cpu` preset for training on several towns, what the demo artifacts are trained with (demo/README.md): `cpu`'s
# number of steps on one `small` town (~1,000 samples) spread over three (~3,000: 14 / 3 / 3 epochs against
# 40 / 8 / 8), and a cross-modal contrast term in stage 3 (not in the paper: model/train/losses.py
# cross_modal_contrast), which moves the cloud descriptors off the image descriptors of other places. Both were
# chosen on a validation town training never saw (benchmarks/validation.md, "Towns training never saw").
extends: cpu
train_image:
  epochs: 14
train_local:
  epochs: 3
train_global:
  epochs: 3
  contrast: 0.01
