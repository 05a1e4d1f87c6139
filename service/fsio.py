"""Atomic, durable file writes: write a temporary file, fsync it, rename it over the target, fsync the folder."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO

TMP_SUFFIX = ".tmp"


def write_atomic(path: Path, data: bytes | memoryview) -> None:
    """After this returns, `path` holds `data` even across a power cut; readers never see a partial file."""
    with atomic_file(path) as out:
        out.write(data)


def copy_atomic(source: BinaryIO, path: Path, chunk: int = 1 << 20) -> int:
    """Stream `source` into `path` durably (as `write_atomic`); returns the number of bytes written."""
    size = 0
    with atomic_file(path) as out:
        while block := source.read(chunk):
            out.write(block)
            size += len(block)
    return size


@contextmanager
def atomic_file(path: Path) -> Iterator[BinaryIO]:
    """A file to write that replaces `path` (fsynced, then renamed, then the folder fsynced) when the block ends.

    The temporary file has a unique name, so two writers of one path never write into each other's file:
    the last rename wins and whichever it is, `path` is whole. A kill mid-write leaves a `*.tmp` that
    `remove_temporaries` deletes at the next start; an exception deletes it at once.
    """
    handle, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=TMP_SUFFIX)
    try:
        with os.fdopen(handle, "wb") as out:
            yield out
            out.flush()
            os.fsync(out.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    fsync_folder(path.parent)


def remove_temporaries(folder: Path) -> None:
    """Delete the temporary files that writers killed mid-write left in `folder` (call it holding the store lock)."""
    for tmp in folder.glob(f"*{TMP_SUFFIX}"):
        tmp.unlink(missing_ok=True)


def fsync_folder(folder: Path) -> None:
    """Make a rename or unlink in `folder` durable."""
    handle = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(handle)
    finally:
        os.close(handle)
