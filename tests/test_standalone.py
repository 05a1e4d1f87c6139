"""The repository stands alone: no tracked file reaches outside it, and the installed package carries its data."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

from model.nets.mobilenet import IMAGENET_WEIGHTS
from model.train.run_config import new_run_config

REPOSITORY = Path(__file__).resolve().parents[1]
SHARED = "../" + "shared"  # split so that this file does not match its own check
PARENTS = re.compile(r"__file__\)\.resolve\(\)\.parents\[(\d+)\]")
PARENT_CHAIN = re.compile(r"__file__\)\.resolve\(\)((?:\.parent)+)")
CONFIG_SUFFIXES = {".py", ".sh", ".yaml", ".yml", ".toml", ".cfg", ".ini"}
ABSOLUTE_CHECKOUT = re.compile(r"""["'\s=](/work|/home|/root|/Users)/""")


def _tracked_files() -> list[Path]:
    listing = subprocess.run(["git", "ls-files", "-z"], cwd=REPOSITORY, capture_output=True, check=True).stdout
    return [REPOSITORY / name for name in listing.decode().split("\0") if name]


def _text(path: Path) -> str | None:
    try:
        return path.read_text(encoding="utf-8")
    except (UnicodeDecodeError, FileNotFoundError):
        return None  # binary data (weights, scans, images), or deleted in the working tree


def test_no_tracked_file_outside_docs_reads_beside_the_repository() -> None:
    offenders = []
    for path in _tracked_files():
        relative = path.relative_to(REPOSITORY)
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
            depths = [int(k) for k in PARENTS.findall(text)] + [len(c) // len(".parent") - 1 for c in PARENT_CHAIN.findall(text)]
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
    # Built from a copy of the tracked files (so nothing is written into the checkout, and nothing untracked
    # helps), without build isolation: the venv's setuptools builds it, with no network (~5 s).
    source = tmp_path / "source"
    for path in _tracked_files():
        if path.is_file():
            (source / path.relative_to(REPOSITORY)).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(path, source / path.relative_to(REPOSITORY))
    build = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w", str(tmp_path), str(source)],
        capture_output=True, text=True, timeout=300,
    )
    assert build.returncode == 0, build.stderr[-3000:]
    (wheel,) = tmp_path.glob("vxp-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert "model/nets/weights/mobilenetv2_imagenet.pt" in names and "model/nets/weights/SOURCE.md" in names
    assert "model/presets/cpu.yaml" in names
    assert not [n for n in names if n.startswith("tests/") or "kitti_object" in n]
