"""The service knows the model only through the artifact folder: it imports neither `model` nor `export`."""

from __future__ import annotations

import subprocess
import sys


def test_service_imports_neither_model_nor_export() -> None:
    code = (
        "import sys, service.main, service.cli, service.jobs, service.encoders, service.formats\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('model', 'export'))\n"
        "print(','.join(bad))\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "", f"the service imported {result.stdout.strip()}"
