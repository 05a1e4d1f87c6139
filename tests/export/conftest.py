"""The export of the tiny trained run of tests/conftest.py, its variants judged on given latencies (`latencies`):
a verdict on this machine's speed would change the exported folder from run to run."""

from __future__ import annotations

from pathlib import Path

import pytest

from export import variants
from export.folder import export_run

FP32_MS = 2.0  # the figures the shared export's variants are judged on: 1.00x fp32, refused on speed alone


def latencies(fp32_ms: float, variant_ms: float) -> variants.Timer:
    """A timer of export/variants.py that reports `fp32_ms` for fp32 (the first session) and `variant_ms` for
    every variant, timing nothing."""
    return lambda sessions, image: [fp32_ms] + [variant_ms] * (len(sessions) - 1)


@pytest.fixture(scope="session")
def artifacts(trained: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("exported") / "artifacts"
    export_run(trained, out, samples=12, progress=False, timer=latencies(FP32_MS, FP32_MS))
    return out
