# `cattaneo-cpu` at `cpu-towns`' step count (its schedule over three `small` towns: 14 image epochs, 3 student
# epochs), the baseline beside `cpu-towns` in the several-town study (`vxp bench synthetic --preset cpu-towns`).
# Without `cpu-towns`' contrast term, which is VXP's addition, not the baseline's.
extends: cattaneo-cpu
train_image:
  epochs: 14
train_global:
  epochs: 3
