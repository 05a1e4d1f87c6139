"""`vxp split`: the validation dataset holds none of the test places, its regions lie in the training area, and
its files are the source's."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from model.data.format import read_dataset
from model.data.geometry import in_test_regions, train_test_split
from model.data.validation import _overlaps, validation_regions, write_validation_dataset
from vxp.cli import main


def test_validation_dataset_drops_the_test_places_and_validates_inside_the_training_area(town: Path, tmp_path: Path):
    source = read_dataset(town)
    val = write_validation_dataset(source, tmp_path / "val", seed=0)

    assert not in_test_regions(val.positions(), source.header.test_regions).any()
    source_train, _ = train_test_split(source)
    assert len(val) == len(source_train)
    assert {s.image for s in val.samples} == {source.samples[i].image for i in source_train}
    assert all(Path(s.cloud).is_file() for s in val.samples)

    regions = val.header.test_regions
    assert len(regions) == len(source.header.test_regions)
    for k, box in enumerate(regions):
        assert not any(_overlaps(box, test) for test in source.header.test_regions)
        assert not any(_overlaps(box, other) for other in regions[k + 1 :])
    least = min(int(r.contains(*source.positions().T).sum()) for r in source.header.test_regions)
    assert all(2 * r.contains(*val.positions().T).sum() >= least for r in regions)
    train, queries = train_test_split(val)
    assert len(queries) > 0 and len(train) + len(queries) == len(val)


def test_validation_regions_are_fixed_by_the_seed(town: Path):
    source = read_dataset(town)
    assert validation_regions(source, seed=3) == validation_regions(source, seed=3)
    assert validation_regions(source, seed=3) != validation_regions(source, seed=4)


def test_split_cli_refuses_a_full_folder_and_too_many_regions(town: Path, tmp_path: Path, capsys):
    out = tmp_path / "val"
    assert main(["split", str(town), "--out", str(out)]) == 0
    before = (out / "dataset.yaml").read_text()
    assert main(["split", str(town), "--out", str(out), "--seed", "1"]) == 2
    assert "not empty" in capsys.readouterr().err
    assert (out / "dataset.yaml").read_text() == before
    assert main(["split", str(town), "--out", str(out), "--seed", "1", "--force"]) == 0
    assert (out / "dataset.yaml").read_text() != before

    assert main(["split", str(town), "--out", str(tmp_path / "many"), "--regions", "500"]) == 2
    err = capsys.readouterr().err
    assert "room for only" in err and "--regions" in err and "Traceback" not in err
    assert not (tmp_path / "many" / "dataset.yaml").exists()
    assert np.isfinite(read_dataset(out).positions()).all()
