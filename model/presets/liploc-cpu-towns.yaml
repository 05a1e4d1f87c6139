# `liploc-cpu` at `cpu-towns`' step count (a third of its epochs over three `small` towns), the baseline beside
# `cpu-towns` in the several-town study (`vxp bench synthetic --preset cpu-towns`).
extends: liploc-cpu
train_liploc:
  epochs: 7
