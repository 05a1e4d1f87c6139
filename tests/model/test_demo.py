"""The demo's seed archive: one synthetic run's scans in the service's bulk-archive layout."""

from __future__ import annotations

import argparse
import csv
import io
import json
import os
import socket
import tarfile
from pathlib import Path

import numpy as np
import pytest

from model.data.format import load_cloud, read_dataset
from model.synth.town import generate, preset
from vxp import demo
from vxp.demo import (
    DEMO_ARTIFACTS,
    DEMO_CACHE,
    DEMO_TOWN_SEED,
    MAP_RUN,
    _seed_archive,
    add_arguments,
    demo_settings,
    demo_store,
)


def test_seed_archive_holds_every_scan_of_the_map_run_with_its_pose(tmp_path: Path) -> None:
    town = tmp_path / "town"
    generate(preset("tiny", 0), town, progress=False)
    archive = tmp_path / "map.tar"
    _seed_archive(town, archive)
    ds = read_dataset(town)
    with tarfile.open(archive) as tar:
        rows = list(csv.DictReader(io.StringIO(tar.extractfile("places.csv").read().decode())))
        indices = ds.run_indices(MAP_RUN)
        assert len(rows) == len(indices)
        first = ds.samples[int(indices[0])]
        assert float(rows[0]["northing"]) == first.northing and float(rows[0]["yaw"]) == first.yaw
        member = np.frombuffer(tar.extractfile(rows[0]["file"]).read(), dtype=np.float32).reshape(-1, 4)
        assert np.array_equal(member, load_cloud(first.cloud))
    assert not archive.with_suffix(".tmp").exists()


def test_each_demo_model_gets_its_own_store(tmp_path: Path) -> None:
    """A store filled by an earlier demo model would refuse the new model's queries (409): a new model, a new store."""
    for name, model_hash in (("a", "1" * 16), ("b", "2" * 16)):
        (tmp_path / name).mkdir()
        (tmp_path / name / "manifest.json").write_text(json.dumps({"model_hash": model_hash}))
    assert demo_store(tmp_path / "a") != demo_store(tmp_path / "b")
    assert demo_store(tmp_path / "a") == DEMO_CACHE / f"store-111111111111-town{DEMO_TOWN_SEED}"
    assert demo_store(tmp_path / "missing").name == f"store-unknown-town{DEMO_TOWN_SEED}"


def test_the_demo_settings_take_the_place_of_the_environment_but_not_of_the_folder_options(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    for name in [name for name in os.environ if name.startswith("VXP_")]:
        monkeypatch.delenv(name)
    monkeypatch.setenv("VXP_ARTIFACTS", str(tmp_path / "env-artifacts"))  # the demo serves its own
    monkeypatch.setenv("VXP_SEED_MODALITY", "image")  # the demo map holds scans
    monkeypatch.setenv("VXP_MAX_POINTS", "10")  # not the demo's: the variable counts
    before = dict(os.environ)
    archive = tmp_path / "map.tar"
    settings = demo_settings(parser.parse_args(["--demo", "--seed-map", "other"]), archive)
    assert dict(os.environ) == before
    assert (settings.artifacts, settings.store) == (DEMO_ARTIFACTS, demo_store(DEMO_ARTIFACTS))
    assert (settings.seed_archive, settings.seed_map, settings.seed_modality) == (archive, "demo", "cloud")
    assert settings.max_points == 10
    chosen = demo_settings(parser.parse_args(["--demo", "--artifacts", "a", "--store", "s"]), archive)
    assert (chosen.artifacts, chosen.store) == (Path("a"), Path("s"))


def test_a_port_in_use_is_told_before_the_demo_town_is_generated(monkeypatch, capsys) -> None:
    def generated() -> None:
        raise AssertionError("the demo town was generated for a port that is in use")

    monkeypatch.setattr(demo, "prepare_demo", generated)
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    with socket.create_server(("127.0.0.1", 0)) as taken:
        port = taken.getsockname()[1]
        assert demo.run(parser.parse_args(["--demo", "--port", str(port)])) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"vxp serve: error: cannot listen on 127.0.0.1:{port}: ") and err.count("\n") == 1
