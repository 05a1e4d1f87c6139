"""The demo's seed archive: one synthetic run's scans in the service's bulk-archive layout."""

from __future__ import annotations

import csv
import io
import tarfile
from pathlib import Path

import numpy as np

from model.data.format import load_cloud, read_dataset
from model.demo import MAP_RUN, _seed_archive
from model.synth.town import generate, preset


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
