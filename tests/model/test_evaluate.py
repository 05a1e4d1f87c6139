"""Evaluation's descriptor cache: one run evaluated on two towns whose runs share names, in either order, and a
dataset file replaced in place."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from model.data.format import read_dataset
from model.eval.evaluate import evaluate_run, run_descriptors
from model.synth.town import generate, preset
from vxp.cli import main


@pytest.fixture(scope="module")
def other_town(tmp_path_factory) -> Path:
    """A second tiny town: the same run names as `town` (run00, run01), other streets and scans."""
    out = tmp_path_factory.mktemp("other_town")
    generate(preset("tiny", 1), out, progress=False)
    return out


def _copy_run(trained: Path, dest: Path) -> Path:
    """The trained run without its eval folder: nothing cached yet, and the shared run is left as it is."""
    shutil.copytree(trained, dest, ignore=shutil.ignore_patterns("eval"))
    return dest


def _evaluate(run: Path, data: Path, cli: bool = False) -> tuple[dict, dict[str, dict[str, np.ndarray]]]:
    """Evaluate RUN on the dataset at DATA (in process or as `vxp eval RUN --dataset DATA`): the figures of
    results.json and the descriptors per modality and run."""
    if cli:
        assert main(["eval", str(run), "--dataset", str(data), "--modes", "2D-3D", "--quiet"]) == 0
    else:
        evaluate_run(run, read_dataset(data), ["2D-3D"], progress=False)
    figures = json.loads((run / "eval" / "results.json").read_text())["modes"]
    dataset = read_dataset(data)
    return figures, {m: run_descriptors(run, dataset, m, progress=False) for m in ("image", "cloud")}


def _assert_same(got: tuple[dict, dict], fresh: tuple[dict, dict]) -> None:
    assert got[0] == fresh[0]
    for modality, runs in fresh[1].items():
        assert runs.keys() == got[1][modality].keys()
        assert all(np.array_equal(got[1][modality][run], runs[run]) for run in runs)


def test_one_run_on_two_towns_with_the_same_run_names_gets_each_towns_own_results(
    trained: Path, town: Path, other_town: Path, tmp_path: Path
) -> None:
    assert read_dataset(town).runs == read_dataset(other_town).runs
    first, second = _copy_run(trained, tmp_path / "first"), _copy_run(trained, tmp_path / "second")
    # Each town evaluated first on its own copy of the run, with nothing cached: the fresh results.
    fresh_a = _evaluate(first, town)
    fresh_b = _evaluate(second, other_town, cli=True)
    assert not np.array_equal(fresh_a[1]["image"]["run00"], fresh_b[1]["image"]["run00"])
    cache = first / "eval" / "descriptors"
    written = {p: p.stat().st_mtime_ns for p in cache.rglob("*.npy")}
    # A, B, A again on one run; B, A on the other.
    _assert_same(_evaluate(first, other_town), fresh_b)
    _assert_same(_evaluate(first, town), fresh_a)
    _assert_same(_evaluate(second, town, cli=True), fresh_a)
    # One folder per town; A's descriptors were read back the third time, not computed again.
    assert len(list(cache.iterdir())) == 2
    assert all(p.stat().st_mtime_ns == t for p, t in written.items())


def test_an_image_replaced_in_place_is_not_read_from_the_cache(trained: Path, town: Path, tmp_path: Path) -> None:
    run, data = _copy_run(trained, tmp_path / "run"), tmp_path / "town"
    shutil.copytree(town, data)
    dataset = read_dataset(data)
    before = run_descriptors(run, dataset, "image", progress=False)["run00"]
    first, second = (dataset.samples[i].image for i in dataset.run_indices("run00")[:2])
    shutil.copyfile(second, first)  # samples.csv unchanged
    after = run_descriptors(run, read_dataset(data), "image", progress=False)["run00"]
    assert np.array_equal(after[0], before[1]) and np.array_equal(after[1:], before[1:])
