"""The checkout as the tests see it: the files git tracks, and the project's wheel built from a copy of some of
them (so nothing is written into the checkout, and nothing untracked helps)."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

REPOSITORY = Path(__file__).resolve().parents[1]


def tracked_files() -> list[str]:
    """The paths, relative to the repository, of the files git tracks that the working tree has."""
    listing = subprocess.run(["git", "ls-files", "-z"], cwd=REPOSITORY, capture_output=True, check=True).stdout
    return [name for name in listing.decode().split("\0") if name and (REPOSITORY / name).is_file()]


def copy_files(relative_paths: list[str], out: Path) -> Path:
    for relative in relative_paths:
        (out / relative).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(REPOSITORY / relative, out / relative)
    return out


def build_wheel(source: Path, out: Path) -> Path:
    """The project's wheel from the folder `source`, built by this venv's setuptools (no build isolation: no
    network)."""
    build = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w", str(out), str(source)],
        check=False, capture_output=True, text=True, timeout=300,
    )
    assert build.returncode == 0, f"pip wheel {source} failed:\n{build.stderr[-3000:]}"
    (wheel,) = Path(out).glob("vxp-*.whl")
    return wheel
