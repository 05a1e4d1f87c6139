# `cattaneo-cpu` at `cpu-towns`' image schedule over three `small` towns (14 image epochs), the baseline beside
# `cpu-towns` in the several-town study (`vxp bench synthetic --preset cpu-towns`), with 6 student epochs (chosen on
# validation town 50, benchmarks/validation.md). Without `cpu-towns`' contrast term, which is VXP's addition, not
# the baseline's.
extends: cattaneo-cpu
train_image:
  epochs: 14
train_global:
  epochs: 6
