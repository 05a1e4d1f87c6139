"""common/fsio.py: atomic writes give a file the mode open() would (0666 less the umask), whichever way it is
written."""

from __future__ import annotations

import io
import os
import stat
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from common.fsio import TMP_SUFFIX, atomic_file, copy_atomic, write_atomic


@contextmanager
def umask(mask: int) -> Iterator[None]:
    old = os.umask(mask)
    try:
        yield
    finally:
        os.umask(old)


def mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


@pytest.mark.parametrize(("mask", "expected"), [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)],
                         ids=["umask-022", "umask-077", "umask-002"])
def test_every_atomic_write_honours_the_umask(tmp_path: Path, mask: int, expected: int) -> None:
    with umask(mask):
        write_atomic(tmp_path / "written", b"data")
        copy_atomic(io.BytesIO(b"data" * 1000), tmp_path / "copied", chunk=1000)
        with atomic_file(tmp_path / "streamed") as out:
            out.write(b"data")
    for name in ("written", "copied", "streamed"):
        assert mode(tmp_path / name) == expected, name
    assert (tmp_path / "copied").read_bytes() == b"data" * 1000
    assert not list(tmp_path.glob(f"*{TMP_SUFFIX}"))


def test_a_replaced_file_takes_the_new_files_mode(tmp_path: Path) -> None:
    path = tmp_path / "index.bin"
    path.write_bytes(b"old")
    path.chmod(0o600)
    with umask(0o022):
        write_atomic(path, b"new")
    assert path.read_bytes() == b"new" and mode(path) == 0o644


def test_a_failed_write_leaves_the_target_and_no_temporary(tmp_path: Path) -> None:
    path = tmp_path / "checkpoint.pt"
    path.write_bytes(b"old")
    with pytest.raises(RuntimeError), atomic_file(path) as out:
        out.write(b"half")
        raise RuntimeError("killed mid-write")
    assert path.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint.pt"]
