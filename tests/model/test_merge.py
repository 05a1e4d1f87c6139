"""`vxp merge`: several place datasets as one, each input kept apart in space; and evaluation with every sample as a
query (a town held out of training)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from model.data.format import read_dataset, write_header
from model.data.geometry import train_test_split
from model.data.merge import SPACING_M, merge
from model.errors import DatasetError
from model.eval.recall import RunSamples
from vxp.cli import main


def test_merged_towns_keep_their_runs_regions_and_files_apart(town: Path, tmp_path: Path) -> None:
    one = read_dataset(town)
    merged = merge([one, one], tmp_path / "merged")
    assert len(merged) == 2 * len(one)
    assert merged.runs == tuple(f"{k}_{run}" for k in (0, 1) for run in one.runs)
    for k in (0, 1):
        for run in one.runs:
            original, moved = one.run_indices(run), merged.run_indices(f"{k}_{run}")
            np.testing.assert_allclose(merged.positions(moved),
                                       one.positions(original) + np.array([0.0, k * SPACING_M]))
            assert [merged.samples[i].cloud for i in moved] == [one.samples[i].cloud for i in original]
    assert len(merged.header.test_regions) == 2 * len(one.header.test_regions)
    train, test = train_test_split(merged)
    train_one, test_one = train_test_split(one)
    assert (len(train), len(test)) == (2 * len(train_one), 2 * len(test_one))
    xy = merged.positions()
    first, second = xy[: len(one)], xy[len(one):]
    gap = np.min(np.abs(first[:, None, 1] - second[None, :, 1]))
    assert gap > 10 * merged.header.train.negative_m  # no positive or negative crosses towns


def test_merge_refuses_datasets_of_different_protocols_and_an_existing_folder(town: Path, tmp_path: Path) -> None:
    other = tmp_path / "other"
    one = read_dataset(town)
    merge([one, one], other)  # a copy of the header and CSVs, pointing at the same files
    changed = dataclasses.replace(read_dataset(other).header, eval=dataclasses.replace(one.header.eval, positive_m=7.0))
    write_header(other, changed)
    with pytest.raises(DatasetError, match="its eval differs"):
        merge([one, read_dataset(other)], tmp_path / "m2")
    with pytest.raises(DatasetError, match="exists already"):
        merge([one, one], other)
    with pytest.raises(DatasetError, match="at least two"):
        merge([one], tmp_path / "m3")


def test_the_merge_command(town: Path, tmp_path: Path, capsys) -> None:
    assert main(["merge", str(town), str(town), "--out", str(tmp_path / "m"), "--name", "two"]) == 0
    assert "samples in" in capsys.readouterr().out
    assert read_dataset(tmp_path / "m").header.name == "two"


def test_every_sample_is_a_query_of_a_held_out_town(town: Path) -> None:
    dataset = read_dataset(town)
    run = dataset.runs[0]
    in_regions = RunSamples.from_dataset(dataset, run)
    whole = RunSamples.from_dataset(dataset, run, queries="all")
    assert 0 < in_regions.is_query.sum() < len(in_regions.is_query)
    assert whole.is_query.all()
    with pytest.raises(Exception, match="queries must be one of"):
        RunSamples.from_dataset(dataset, run, queries="some")
