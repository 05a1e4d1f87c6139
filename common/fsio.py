"""File-system safety shared by the service and the training side: atomic, durable writes (write a temporary
file, fsync it, rename it over the target, fsync the folder) and exclusive folder locks.

It imports nothing of the project, so `service` and `model` may both import it without importing each other.
"""

from __future__ import annotations

import fcntl
import io
import os
import secrets
import tarfile
import time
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
    handle, tmp = _create_temporary(path)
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


def _create_temporary(path: Path) -> tuple[int, Path]:
    """A new file of a unique name beside `path`, opened for writing. Its mode is 0666 less the umask, as open()
    gives a file (tempfile.mkstemp's 0600 would keep a checkpoint or an archive from every other user)."""
    while True:
        tmp = path.parent / f"{path.name}.{secrets.token_hex(8)}{TMP_SUFFIX}"
        try:
            return os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o666), tmp
        except FileExistsError:
            continue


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


class FolderInUse(Exception):
    """Another holder has the folder's lock; `holder` is the pid it recorded."""

    def __init__(self, folder: Path, holder: str) -> None:
        super().__init__(f"{folder} is locked by pid {holder}")
        self.folder, self.holder = folder, holder


class FolderLock:
    """An exclusive lock on a folder (flock on FOLDER/vxp.lock, which records the holder's pid), held until
    `release` or the end of a `with` block. A second holder, in another process or in this one, gets
    FolderInUse. The kernel drops the lock when its holder dies, even by SIGKILL, so a crash never leaves a
    folder locked."""

    NAME = "vxp.lock"

    def __init__(self, folder: Path) -> None:
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        self._fd: int | None = os.open(folder / self.NAME, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(self._fd, 32, 0).decode(errors="replace").strip() or "unknown"
            self.release()
            raise FolderInUse(folder, holder) from None
        os.ftruncate(self._fd, 0)
        os.pwrite(self._fd, f"{os.getpid()}\n".encode(), 0)

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing the only descriptor releases the lock
            self._fd = None

    def __enter__(self) -> FolderLock:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def add_tar_member(tar: tarfile.TarFile, name: str, data: bytes) -> None:
    """Add bytes to a tar archive as a regular file (mode 644, now)."""
    info = tarfile.TarInfo(name)
    info.size = len(data)
    info.mtime = int(time.time())
    info.mode = 0o644
    tar.addfile(info, io.BytesIO(data))
