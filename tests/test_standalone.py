"""The repository stands alone: no tracked file reaches outside it, and the installed package carries its data."""

from __future__ import annotations

import re
import zipfile
from pathlib import Path

from model.nets.mobilenet import IMAGENET_WEIGHTS
from model.train.run_config import new_run_config
from tests.repository import REPOSITORY, build_wheel, copy_files, tracked_files

SHARED = "../" + "shared"  # split so that this file does not match its own check
PARENTS = re.compile(r"__file__\)\.resolve\(\)\.parents\[(\d+)\]")
PARENT_CHAIN = re.compile(r"__file__\)\.resolve\(\)((?:\.parent)+)")
CONFIG_SUFFIXES = {".py", ".sh", ".yaml", ".yml", ".toml", ".cfg", ".ini"}
ABSOLUTE_CHECKOUT = re.compile(r"""["'\s=](/work|/home|/root|/Users)/""")


def _text(path: Path) -> str | None:
    try:
        return path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        return None  # binary data (weights, scans, images)


def test_no_tracked_file_outside_docs_reads_beside_the_repository() -> None:
    offenders = []
    for name in tracked_files():
        path, relative = REPOSITORY / name, Path(name)
        text = _text(path)
        if text is None or relative.parts[0] == "docs":
            continue
        if SHARED in text:
            offenders.append(f"{relative}: mentions {SHARED}")
        if path.suffix in CONFIG_SUFFIXES or relative.as_posix() in (".ci/run", "dev.sh"):
            for match in ABSOLUTE_CHECKOUT.finditer(text):
                offenders.append(f"{relative}: absolute path {text[match.start():match.start() + 40].strip()!r}")
        if path.suffix == ".py":
            # Path(__file__).resolve().parents[k] is the repository root for k = len(parts) - 1; more climbs out.
            depths = [int(k) for k in PARENTS.findall(text)]
            depths += [len(c) // len(".parent") - 1 for c in PARENT_CHAIN.findall(text)]
            offenders += [f"{relative}: climbs {k + 1} folders up" for k in depths if k > len(relative.parts) - 1]
    assert not offenders, "\n".join(offenders)


def test_the_check_sees_a_climb_past_the_root() -> None:
    # The patterns above on the forms they must catch (a check that matches nothing passes vacuously); the samples
    # are split so that this file does not match them itself.
    resolved = "Path(__file__)" + ".resolve()"
    assert PARENTS.findall(resolved + '.parents[3] / "x"') == ["3"]
    assert PARENT_CHAIN.findall(resolved + ".parent.parent") == [".parent.parent"]
    assert ABSOLUTE_CHECKOUT.search('DATA = "/work' + '/main/data"') and not ABSOLUTE_CHECKOUT.search('"tests/data"')


def test_the_cpu_preset_finds_the_packaged_weights(tmp_path: Path) -> None:
    cfg = new_run_config(tmp_path / "dataset", "cpu")
    assert Path(cfg.image.pretrained) == IMAGENET_WEIGHTS.resolve() and IMAGENET_WEIGHTS.is_file()
    assert IMAGENET_WEIGHTS.is_relative_to(REPOSITORY / "model")


def test_the_wheel_ships_the_weights_and_not_the_test_data(tmp_path: Path) -> None:
    wheel = build_wheel(copy_files(tracked_files(), tmp_path / "source"), tmp_path)
    names = zipfile.ZipFile(wheel).namelist()
    assert "model/nets/weights/mobilenetv2_imagenet.pt" in names and "model/nets/weights/SOURCE.md" in names
    assert "model/presets/cpu.yaml" in names
    assert not [n for n in names if n.startswith("tests/") or "kitti_object" in n]
