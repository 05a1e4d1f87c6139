"""Which device a job runs on: `--device auto|cpu|cuda[:N]` for training, evaluation, export parity and the
benchmarks. "auto" is the first CUDA device when torch sees one, else the CPU."""

from __future__ import annotations

import torch

from model.errors import VxpError

DEVICE_HELP = "auto (CUDA when present, else CPU), cpu, cuda or cuda:N"


def resolve_device(spec: str = "auto") -> torch.device:
    if spec == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(spec)
    except (RuntimeError, ValueError):
        raise VxpError(f"--device {spec!r}: expected {DEVICE_HELP}") from None
    if device.type not in ("cpu", "cuda"):
        raise VxpError(f"--device {spec!r}: expected {DEVICE_HELP}")
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise VxpError(f"--device {spec}: this torch sees no CUDA device (a CPU-only build, or no GPU);"
                           " use --device cpu")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise VxpError(f"--device {spec}: only {torch.cuda.device_count()} CUDA device(s) visible")
    return device
