"""Atomic, durable file writes: write a temporary file, fsync it, rename it over the target, fsync the folder."""

from __future__ import annotations

import os
from pathlib import Path
from typing import BinaryIO


def write_atomic(path: Path, data: bytes | memoryview) -> None:
    """After this returns, `path` holds `data` even across a power cut; readers never see a partial file."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as handle:
        handle.write(data)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(tmp, path)
    fsync_folder(path.parent)


def copy_atomic(source: BinaryIO, path: Path, chunk: int = 1 << 20) -> int:
    """Stream `source` into `path` durably (as `write_atomic`); returns the number of bytes written."""
    tmp = path.with_name(path.name + ".tmp")
    size = 0
    with open(tmp, "wb") as handle:
        while block := source.read(chunk):
            handle.write(block)
            size += len(block)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(tmp, path)
    fsync_folder(path.parent)
    return size


def fsync_folder(folder: Path) -> None:
    """Make a rename or unlink in `folder` durable."""
    handle = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(handle)
    finally:
        os.close(handle)
