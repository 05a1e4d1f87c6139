"""The export of the tiny trained run of tests/conftest.py."""

from __future__ import annotations

from pathlib import Path

import pytest

from export.folder import export_run


@pytest.fixture(scope="session")
def artifacts(trained: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("exported") / "artifacts"
    export_run(trained, out, samples=12, progress=False)
    return out
