"""The demo's seed archive: one synthetic run's scans in the service's bulk-archive layout."""

from __future__ import annotations

import csv
import io
import json
import tarfile
from pathlib import Path

import numpy as np

from model.data.format import load_cloud, read_dataset
from model.synth.town import generate, preset
from vxp.demo import DEMO_CACHE, MAP_RUN, _seed_archive, demo_store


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
    assert demo_store(tmp_path / "a") == DEMO_CACHE / "store-111111111111"
    assert demo_store(tmp_path / "missing").name == "store-unknown"
