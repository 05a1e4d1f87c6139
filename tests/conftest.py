"""Test-suite settings: the suite runs on 2 cores with two pytest-xdist workers, so each worker uses one torch
thread (two threads per worker oversubscribe the cores; spconv's CPU kernels are also only exact single-threaded).
Also the tiny trained VXP run that the training, evaluation and export tests share (~15-35 s per worker)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from model.data.format import read_dataset
from model.synth.town import generate, preset
from model.train.global_stage import train_global
from model.train.image_stage import train_image
from model.train.local_stage import train_local
from model.train.run_config import new_run_config, save_run_config

torch.set_num_threads(1)

# Small enough for the test suite: 64 x 48 images (an 8 x 6 local map), a narrow voxel stack, short epochs.
TINY = [
    "image.image_width=64",
    "image.image_height=48",
    "cloud.network.vfe_channels=[8, 16]",
    "cloud.network.conv_input=8",
    "cloud.network.encoder1=[8]",
    "cloud.network.encoder2=[16, 16]",
    "cloud.network.encoder3=[16, 16]",
    "cloud.voxel.voxel_size=[0.8, 0.8, 0.4]",
    "cloud.voxel.max_voxels=3000",
    "train_image.epochs=2",
    "train_image.batch={start: 8, rate: 1.4, threshold: 0.7, maximum: 12}",
    "train_local.epochs=1",
    "train_local.batch_size=8",
    "train_global.epochs=1",
    "train_global.batch_size=8",
]


@pytest.fixture(scope="session")
def town(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("town")
    generate(preset("tiny", 0), out, progress=False)
    return out


@pytest.fixture(scope="session")
def trained(town: Path, tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("run")
    cfg = new_run_config(town, "cpu", TINY)
    save_run_config(run, cfg)
    ds = read_dataset(town)
    train_image(run, ds, cfg.image, cfg.train_image, cfg.seed, progress=False)
    train_local(run, ds, cfg.cloud, cfg.train_local, cfg.seed, progress=False)
    train_global(run, ds, cfg.cloud, cfg.train_global, cfg.seed, progress=False)
    return run
