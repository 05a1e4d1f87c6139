"""`vxp eval ARTIFACTS --dataset DS`: a shipped model scored through its exported encoders agrees with its run."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from model.data.format import read_dataset
from model.eval.artifacts import artifact_descriptors
from model.eval.evaluate import MODES, evaluate_run, run_descriptors
from vxp.cli import main


def test_the_exported_encoders_give_the_runs_descriptors(town: Path, trained: Path, artifacts: Path) -> None:
    dataset = read_dataset(town)
    for modality in ("image", "cloud"):
        exported = artifact_descriptors(artifacts, dataset, modality, progress=False)
        eager = run_descriptors(trained, dataset, modality, progress=False)
        assert exported.keys() == eager.keys()
        for run in eager:
            x, y = exported[run], eager[run]
            assert x.shape == y.shape
            cosine = (x * y).sum(1) / np.linalg.norm(x, axis=1) / np.linalg.norm(y, axis=1)
            assert cosine.min() > 0.9999, (modality, run)


def test_an_artifact_folder_is_evaluated_in_every_mode(town: Path, trained: Path, artifacts: Path,
                                                       tmp_path: Path) -> None:
    dataset = read_dataset(town)
    from_run = evaluate_run(trained, dataset, out_dir=tmp_path / "run", progress=False)
    from_artifacts = evaluate_run(artifacts, dataset, out_dir=tmp_path / "artifacts", progress=False)
    for mode in MODES:
        assert from_artifacts[mode].mean.num_evaluated == from_run[mode].mean.num_evaluated > 0
    # The tiny run's cloud descriptors are all but identical (its cloud network is barely trained), so only the
    # image rankings are stable enough to compare.
    np.testing.assert_allclose(from_artifacts["2D-2D"].mean.recall_at, from_run["2D-2D"].mean.recall_at)
    assert (tmp_path / "artifacts" / "results.json").is_file()


def test_an_artifact_folder_needs_a_dataset(artifacts: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["eval", str(artifacts)]) == 2
    assert "give the dataset to evaluate it on with --dataset" in capsys.readouterr().err
