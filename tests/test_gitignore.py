"""The folders the README has a user write into the checkout (datasets, runs, artifacts, a map store) are
ignored by git, so following the README leaves `git status` clean."""

from __future__ import annotations

import re
import subprocess

from tests.repository import REPOSITORY, tracked_files

# Output paths of the README's commands: --out, --run(s), --store, --dataset/--data, `vxp synth OUT`,
# `vxp convert NAME RAW OUT`, and the compose file's artifact folder (docker/artifacts).
OUTPUT = re.compile(r"(?:--out|--runs?|--store|--dataset|--data)\s+([a-z][\w./-]*)|vxp synth\s+([a-z][\w./-]*)"
                    r"|vxp convert\s+\w+\s+\S+\s+([a-z][\w./-]*)|`(docker/artifacts)`")


def readme_folders() -> set[str]:
    """The folders those paths create: the top one, or docker/artifacts; files (scans.tar) and tracked folders
    (benchmarks/, whose reports are committed) left out."""
    tracked = {name.split("/")[0] for name in tracked_files()}
    folders = set()
    for match in OUTPUT.finditer((REPOSITORY / "README.md").read_text()):
        path = next(group for group in match.groups() if group)
        top = path if path.startswith("docker/") else path.split("/")[0]
        if top not in tracked and "." not in top:
            folders.add(top)
    return folders


def ignored(paths: list[str]) -> list[str]:
    """Those of `paths` that git ignores (check-ignore exits 1 when it is none of them)."""
    return subprocess.run(["git", "check-ignore", "--no-index", *paths], cwd=REPOSITORY, capture_output=True,
                          text=True, check=False).stdout.split()


def test_every_folder_the_readme_writes_is_ignored() -> None:
    folders = readme_folders()
    assert {"data", "runs", "artifacts", "store", "docker/artifacts"} <= folders
    probes = [f"{folder}/anything" for folder in sorted(folders)]
    assert ignored(probes) == probes


def test_the_ignored_folders_are_the_repository_roots() -> None:
    """Anchored to the root, as /runs/ is: a folder of one of those names inside the tree is not ignored."""
    assert ignored(["tests/data/store/x", "service/artifacts/x", "docs/runs/x"]) == []
