# `liploc-cpu` at `cpu-towns`' step count (a third of its epochs over three `small` towns), the baseline beside
# `cpu-towns` in the several-town study (`vxp bench synthetic --preset cpu-towns`), at learning rate 1e-3 (chosen on
# validation town 50, benchmarks/validation.md).
extends: liploc-cpu
train_liploc:
  epochs: 7
  lr: 1.0e-3
