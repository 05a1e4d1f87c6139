"""The training input pipeline: batches prepared in worker processes are the ones prepared in the training
process, and a stage trained with workers learns exactly what it learns without."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import torch

from model.data.format import read_dataset
from model.data.pipeline import batch_generator, prepared
from model.nets.loaders import LOCAL_STAGE, checkpoint_path, load_cloud_network
from model.train.local_stage import train_local
from model.train.run_config import read_run_config


def _load(position: int, batch: list[int]) -> tuple[torch.Tensor, int]:
    return torch.rand(2, generator=batch_generator(7, 1, position)) + sum(batch), position


def test_workers_prepare_the_same_batches_in_the_same_order() -> None:
    batches = [[i, i + 1] for i in range(0, 20, 2)]
    inline = list(prepared(batches, _load, workers=0))
    in_workers = list(prepared(batches, _load, workers=2, prefetch=3))
    assert [p for _, p in in_workers] == list(range(10))
    assert all(torch.equal(a, b) for (a, _), (b, _) in zip(inline, in_workers))
    with pytest.raises(ValueError, match="workers must be >= 0"):
        prepared(batches, _load, workers=-1)


def test_a_stage_trained_with_workers_learns_what_it_learns_without(trained: Path, town: Path, tmp_path: Path) -> None:
    cfg, dataset = read_run_config(trained), read_dataset(town)
    runs = []
    for workers in (0, 2):
        run = tmp_path / f"workers{workers}"
        shutil.copytree(trained, run, ignore=shutil.ignore_patterns("local", "global", "eval"))
        train_local(run, dataset, cfg.cloud, cfg.train_local, cfg.seed, progress=False, workers=workers)
        runs.append(load_cloud_network(checkpoint_path(run, LOCAL_STAGE)).state_dict())
    assert runs[0].keys() == runs[1].keys()
    assert all(torch.equal(runs[0][k], runs[1][k]) for k in runs[0])
