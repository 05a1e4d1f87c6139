"""A tiny VXP run trained for real (tiny synthetic town, the training tests' settings, ~15 s) and its export."""

from __future__ import annotations

from pathlib import Path

import pytest

from export.artifacts import export_run
from model.data.format import read_dataset
from model.run_config import new_run_config, save_run_config
from model.synth.town import generate, preset
from model.train_global import train_global
from model.train_image import train_image
from model.train_local import train_local
from tests.model.test_training import TINY  # the training tests' tiny network and short epochs


@pytest.fixture(scope="session")
def town(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("town")
    generate(preset("tiny", 0), out, progress=False)
    return out


@pytest.fixture(scope="session")
def trained(town: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    run = tmp_path_factory.mktemp("runs") / "tiny-run"
    cfg = new_run_config(town, "cpu", TINY)
    save_run_config(run, cfg)
    dataset = read_dataset(town)
    train_image(run, dataset, cfg.image, cfg.train_image, cfg.seed, progress=False)
    train_local(run, dataset, cfg.cloud, cfg.train_local, cfg.seed, progress=False)
    train_global(run, dataset, cfg.cloud, cfg.train_global, cfg.seed, progress=False)
    return run


@pytest.fixture(scope="session")
def artifacts(trained: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("exported") / "artifacts"
    export_run(trained, out, samples=12, progress=False)
    return out
