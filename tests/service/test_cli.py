"""`vxp serve` / `python -m service` refuse bad artifact folders and settings with one line and exit 2."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from service.errors import ConfigError
from service.settings import Settings
from service.store import Store


def serve(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "service", *args], capture_output=True, text=True, timeout=60, check=False)


def test_missing_artifact_folder_is_one_line(tmp_path: Path) -> None:
    result = serve("--artifacts", str(tmp_path / "none"), "--store", str(tmp_path / "store"))
    assert result.returncode == 2
    assert result.stderr.strip().count("\n") == 0 and "manifest.json does not exist" in result.stderr


def test_modified_artifacts_are_refused(artifacts: Path, tmp_path: Path) -> None:
    copy = tmp_path / "artifacts"
    shutil.copytree(artifacts, copy)
    with open(copy / "cloud_encoder.pt", "ab") as handle:
        handle.write(b"tampered")
    result = serve("--artifacts", str(copy), "--store", str(tmp_path / "store"))
    assert result.returncode == 2 and "modified after export" in result.stderr


def test_settings_come_from_the_environment() -> None:
    settings = Settings.from_env({"VXP_ARTIFACTS": "a", "VXP_STORE": "s", "VXP_MAX_POINTS": "10", "VXP_READ_TOKEN": "r"})
    assert (settings.artifacts, settings.max_points, settings.read_token, settings.admin_token) == (
        Path("a"), 10, "r", None)
    with pytest.raises(ConfigError, match="VXP_MAX_POINTS"):
        Settings.from_env({"VXP_ARTIFACTS": "a", "VXP_STORE": "s", "VXP_MAX_POINTS": "many"})
    with pytest.raises(ConfigError, match="VXP_STORE"):
        Settings.from_env({"VXP_ARTIFACTS": "a"})


def test_openapi_spec_is_written_without_artifacts(tmp_path: Path) -> None:
    import json

    from service.cli import openapi_spec

    result = serve("--openapi", str(tmp_path / "spec.json"))
    assert result.returncode == 0, result.stderr
    assert json.loads((tmp_path / "spec.json").read_text()) == openapi_spec()
    unwritable = serve("--openapi", str(tmp_path / "no" / "such" / "spec.json"))
    assert unwritable.returncode == 2 and "cannot write" in unwritable.stderr and "Traceback" not in unwritable.stderr


def test_a_store_in_use_is_one_line(artifacts: Path, tmp_path: Path) -> None:
    store = Store(tmp_path / "store")  # this process holds the store's lock, as a running service would
    try:
        result = serve("--artifacts", str(artifacts), "--store", str(tmp_path / "store"))
    finally:
        store.close()
    assert result.returncode == 2
    assert result.stderr.strip().count("\n") == 0 and f"in use by another VXP service (pid {os.getpid()})" in result.stderr
