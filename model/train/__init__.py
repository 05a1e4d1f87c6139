"""Training: the three stages, their losses, sampler and augmentation, the stage runner and the run config."""
