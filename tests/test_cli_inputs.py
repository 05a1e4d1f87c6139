"""A command given a bad input says so in one line with status 2 and leaves nothing behind: no run folder fixed
to the mistake by its config.yaml, no empty output folder. Every input is checked before the first write."""

from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path

import pytest

from model.train import cli as train_cli
from model.train.cli import prepare_run
from model.train.run_config import CONFIG_NAME, new_run_config, read_run_config, save_run_config
from vxp.cli import main


@pytest.fixture(scope="module")
def untrained(town: Path, tmp_path_factory) -> Path:
    """A run folder with its config and no finished stage."""
    run = tmp_path_factory.mktemp("untrained")
    save_run_config(run, new_run_config(town, "cpu"))
    return run


# name -> argv; OUT is the path that must not exist afterwards, TOWN a valid dataset, UNTRAINED a run folder
# with no finished stage, MISSING a path that does not exist.
BAD_INPUTS = {
    "train, no such dataset": ["train", "all", "--run", "OUT", "--dataset", "MISSING"],
    "train, not a dataset": ["train", "all", "--run", "OUT", "--dataset", "UNTRAINED"],
    "train, unknown preset": ["train", "all", "--run", "OUT", "--dataset", "TOWN", "--preset", "nosuch"],
    "train, unknown key": ["train", "image", "--run", "OUT", "--dataset", "TOWN", "--set", "train_image.epoch=3"],
    "train, stage not of the method": ["train", "local", "--run", "OUT", "--dataset", "TOWN", "--preset",
                                       "liploc-cpu"],
    "train, image from no run": ["train", "all", "--run", "OUT", "--dataset", "TOWN", "--image-from", "MISSING"],
    "train, image from an untrained run": ["train", "all", "--run", "OUT", "--dataset", "TOWN", "--image-from",
                                           "UNTRAINED"],
    "train, no such device": ["train", "all", "--run", "OUT", "--dataset", "TOWN", "--device", "tpu"],
    "train, negative workers": ["train", "all", "--run", "OUT", "--dataset", "TOWN", "--workers", "-1"],
    "eval, no such run": ["eval", "OUT", "--dataset", "TOWN"],
    "eval, untrained run": ["eval", "UNTRAINED", "--out", "OUT"],
    "export, untrained run": ["export", "UNTRAINED", "--out", "OUT/town"],
    "synth, no run": ["synth", "OUT", "--runs", "0"],
    "split, no such dataset": ["split", "MISSING", "--out", "OUT"],
    "merge, no such dataset": ["merge", "TOWN", "MISSING", "--out", "OUT"],
    "georef, no such trajectory": ["georef", "TOWN", "--trajectory", "MISSING", "--out", "OUT/scans.tar", "--range",
                                   "0", "0", "0", "1", "1", "1"],
    "convert, no such download": ["convert", "oxford", "MISSING", "OUT"],
}


@pytest.mark.parametrize("argv", BAD_INPUTS.values(), ids=BAD_INPUTS)
def test_a_bad_input_is_one_line_and_writes_nothing(argv: list[str], town: Path, untrained: Path, tmp_path: Path,
                                                     capsys) -> None:
    paths = {"OUT": tmp_path / "out", "TOWN": town, "UNTRAINED": untrained, "MISSING": tmp_path / "missing"}
    before = sorted(untrained.rglob("*"))
    assert main([str(paths[arg]) if arg in paths else arg.replace("OUT", str(paths["OUT"])) for arg in argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"vxp {argv[0]}: error: ") and err.count("\n") == 1, err
    assert not paths["OUT"].exists()
    assert sorted(untrained.rglob("*")) == before


def test_a_run_started_on_a_wrong_dataset_takes_the_right_one_next(town: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    assert main(["train", "all", "--run", str(run), "--dataset", str(tmp_path / "wrong")]) == 2
    cfg, dataset, new = prepare_run(run, town, "cpu", [])  # what the retry's `vxp train` starts from
    assert new and cfg.dataset == str(town.resolve()) and dataset.root == Path(cfg.dataset)
    assert not (run / CONFIG_NAME).exists()


def test_an_existing_runs_config_stays_fixed(untrained: Path, town: Path, tmp_path: Path, capsys) -> None:
    assert main(["train", "all", "--run", str(untrained), "--set", "seed=3"]) == 2
    assert "this run's config is fixed" in capsys.readouterr().err


def test_a_run_another_process_began_meanwhile_keeps_that_process_s_config(town: Path, tmp_path: Path,
                                                                           monkeypatch) -> None:
    """Two `vxp train` on one new folder: both check it as new, the second takes the lock once the first has saved
    its config, and then trains on that config instead of writing its own over it."""
    run, trained = tmp_path / "run", []
    first = new_run_config(town, "cpu", ["seed=5"])
    real_lock = train_cli.lock_run

    @contextmanager
    def lock_after_the_first(run_dir: Path):
        save_run_config(run_dir, first)  # what the first process wrote while this one waited for the lock
        with real_lock(run_dir):
            yield

    monkeypatch.setattr(train_cli, "lock_run", lock_after_the_first)
    monkeypatch.setattr(train_cli, "train_stage", lambda run_dir, dataset, cfg, stage, *rest: trained.append(cfg))
    assert main(["train", "image", "--run", str(run), "--dataset", str(town), "--quiet"]) == 0
    assert [cfg.seed for cfg in trained] == [5] and read_run_config(run).seed == 5
    # one that asked for another config is refused, as after the first had finished
    assert main(["train", "image", "--run", str(tmp_path / "other"), "--dataset", str(town), "--set", "seed=6"]) == 2
    assert read_run_config(tmp_path / "other").seed == 5
