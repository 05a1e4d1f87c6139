"""Training: the three stages, their losses, sampler and augmentation, the stage runner and the run config.

The package's API, what `vxp train` and the benchmark drivers (vxp/bench/) import from `model.train` (a driver
imports no module of the package itself; tests/bench/test_driver_imports.py checks this):

A run (model/train/run_config.py, runner.py, steps.py)
    RunConfig, CONFIG_NAME          a run's resolved config and its file in the run folder
    new_run_config(dataset, preset, overrides), save_run_config(run_dir, cfg), read_run_config(run_dir)
    lock_run(run_dir)               one training process per run folder
    reuse_image_network(run_dir, source, cfg)   copy another run's trained image network
    train_stage(run_dir, dataset, cfg, stage, progress, device, workers)   train, resume or skip one stage

One training step of a stage, in its two halves (vxp bench gpu times them apart)
    prepare_image_batch, prepare_local_batch, prepare_global_batch   the input pipeline's work for a batch (CPU)
    image_forward, local_forward, global_forward   the forward and loss on a prepared batch, on a device
    PositivePairBatchSampler, training_positives   stage 1's batches of positive pairs
    shuffled_batches                 stages 2 and 3's batches of an epoch
    adam_with_step_decay             a stage's optimiser and schedule
    PRECISIONS, autocast, gradient_scaler, optimizer_step   the forward's precision, the backward and the update
"""

from model.train.global_stage import global_forward, prepare_global_batch
from model.train.image_stage import image_forward, prepare_image_batch
from model.train.local_stage import local_forward, prepare_local_batch
from model.train.run_config import CONFIG_NAME, RunConfig, new_run_config, read_run_config, save_run_config
from model.train.runner import (
    PRECISIONS,
    adam_with_step_decay,
    autocast,
    gradient_scaler,
    lock_run,
    optimizer_step,
    shuffled_batches,
)
from model.train.sampler import PositivePairBatchSampler, training_positives
from model.train.steps import reuse_image_network, train_stage

__all__ = [
    "CONFIG_NAME", "PRECISIONS", "PositivePairBatchSampler", "RunConfig", "adam_with_step_decay", "autocast",
    "global_forward", "gradient_scaler", "image_forward", "local_forward", "lock_run", "new_run_config",
    "optimizer_step", "prepare_global_batch", "prepare_image_batch", "prepare_local_batch", "read_run_config",
    "reuse_image_network", "save_run_config", "shuffled_batches", "train_stage", "training_positives",
]
