"""Every `vxp` command's --help renders as written, and `vxp train --help` lists the presets there are."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import pytest

from model import config
from vxp.bench import BENCHMARKS
from vxp.cli import SUBCOMMANDS, main


def help_text(argv: list[str], capsys) -> str:
    with pytest.raises(SystemExit) as exit_:
        main([*argv, "--help"])
    assert exit_.value.code == 0
    return capsys.readouterr().out


def every_command() -> list[list[str]]:
    convert = ["kitti", "oxford", "vivid", "nuscenes", "kitti360"]
    return [[], *([name] for name in SUBCOMMANDS), *(["convert", name] for name in convert),
            *(["bench", name] for name in BENCHMARKS)]


@pytest.mark.parametrize("argv", every_command(), ids=lambda argv: " ".join(["vxp", *argv]))
def test_every_help_renders_its_percent_signs(argv: list[str], capsys, monkeypatch) -> None:
    """argparse %-formats an argument's help and not a description: a stray % raises, a doubled one shows."""
    monkeypatch.setenv("COLUMNS", "1000")  # one line per entry
    text = help_text(argv, capsys)
    assert "%%" not in text
    if argv in ([], ["eval"]):
        assert "Recall@N and Recall@1%" in text


def test_train_help_lists_every_preset_of_the_preset_folder(tmp_path: Path, capsys, monkeypatch) -> None:
    monkeypatch.setenv("COLUMNS", "1000")

    def listed() -> list[str]:
        entry = re.search(r"--preset PRESET +config preset \(([^)]*): model/presets/\)", help_text(["train"], capsys))
        return entry[1].split(", ")

    names = sorted(path.stem for path in config.PRESETS_DIR.glob("*.yaml"))
    assert len(names) >= 10 and listed() == names
    presets = tmp_path / "presets"  # a new preset appears without editing the help
    shutil.copytree(config.PRESETS_DIR, presets)
    (presets / "mine.yaml").write_text("extends: cpu\n")
    monkeypatch.setattr(config, "PRESETS_DIR", presets)
    assert listed() == sorted([*names, "mine"])
