"""Bulk archives: a tar or zip's members read safely, and the CSV manifests that say what the members are.

Reading checks every archive against bombs and escapes before anything is taken from it: limits on members and
unpacked size (absolute, and relative to the archive's own size: listing a compressed tar decompresses every member
it passes, so a small gzip bomb of zeros would otherwise keep the request busy for its whole unpacked size), member
names that would leave the archive (absolute, Windows or climbing paths), links, devices and
encrypted members refused, and each member read no further than its limit (the size in a header may lie).

A manifest is a CSV with a header; missing, unknown and repeated columns are refused, and every problem names its
line ("places.csv line N: ..."). A places archive (service/jobs.py) has `places.csv` at its root, one row per place:
    file,northing,easting[,height][,yaw][,timestamp][,tags]
`file` is the member's path inside the archive; `tags` a JSON object of strings. A georeferenced archive's
trajectory.csv uses the same parsing (service/georef.py).
"""

from __future__ import annotations

import csv
import io
import json
import lzma
import posixpath
import stat
import tarfile
import zipfile
import zlib
from collections.abc import Callable, Iterator, Sequence
from contextlib import closing
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import IO, TypeVar

from service.errors import BadInput, TooLarge, UnsupportedFormat
from service.store import Pose, check_pose

MANIFEST_NAME = "places.csv"
REQUIRED_COLUMNS = ("file", "northing", "easting")
OPTIONAL_COLUMNS = ("height", "yaw", "timestamp", "tags")
MAX_MANIFEST_BYTES = 64 << 20
# Real archives of point clouds and images unpack to a few times their size; zeros gzip 1000 to 1. Past the floor,
# an archive may unpack to at most MAX_UNPACK_RATIO times its size (listing stops at the member that crosses it).
MAX_UNPACK_RATIO = 100
UNPACK_RATIO_FLOOR = 64 << 20
# What zipfile, tarfile and their decompressors raise on a damaged archive,
ARCHIVE_ERRORS = (zipfile.BadZipFile, tarfile.TarError, EOFError, OSError, zlib.error, lzma.LZMAError)
# and on a member: NotImplementedError for a zip compression method zipfile lacks.
MEMBER_ERRORS = (*ARCHIVE_ERRORS, NotImplementedError)

T = TypeVar("T")


@dataclass(frozen=True)
class Row:
    line: int
    file: str
    pose: Pose
    tags: dict[str, str]


@dataclass(frozen=True)
class Member:
    name: str
    size: int


def safe_name(name: str) -> str:
    """The normalised member path; names that are absolute or climb out of the archive are refused."""
    if "\\" in name or name.startswith("/") or (len(name) > 1 and name[1] == ":"):
        raise BadInput(f"archive member {name!r} has an absolute or Windows path; paths must be relative")
    normal = posixpath.normpath(name)
    if normal == ".." or normal.startswith("../"):
        raise BadInput(f"archive member {name!r} escapes the archive (path traversal)")
    return normal


def _archive_kind(path: Path) -> str:
    with open(path, "rb") as handle:
        head = handle.read(4)
    if head in (b"PK\x03\x04", b"PK\x05\x06"):
        return "zip"
    if tarfile.is_tarfile(path):
        return "tar"
    raise UnsupportedFormat("the bulk upload is not a zip or tar archive (tar may be gzip, bzip2 or xz compressed)")


def _files(path: Path) -> Iterator[tuple[str, int, Callable[[], IO[bytes] | None]]]:
    """(name, declared size, opener) of the archive's regular files in archive order; directories are skipped,
    links, devices and encrypted members refused. Listing and reading both go through here: both see the same."""
    try:
        if _archive_kind(path) == "zip":
            with zipfile.ZipFile(path) as archive:
                for info in archive.infolist():
                    if info.is_dir():
                        continue
                    if stat.S_ISLNK(info.external_attr >> 16):  # a Unix symlink: its data is the target's path
                        raise _not_regular(info.filename)
                    if info.flag_bits & 0x1:  # zipfile would need a password
                        raise BadInput(f"archive member {info.filename!r} is encrypted; encryption is not supported")
                    yield safe_name(info.filename), info.file_size, partial(archive.open, info)
        else:
            with tarfile.open(path, "r:*") as archive:
                for info in archive:
                    if info.isdir():
                        continue
                    if not info.isfile():
                        raise _not_regular(info.name)
                    yield safe_name(info.name), info.size, partial(archive.extractfile, info)
    except ARCHIVE_ERRORS as err:
        raise BadInput(f"the archive is corrupt: {err}") from None


def _not_regular(name: str) -> BadInput:
    return BadInput(f"archive member {name!r} is a link or device; only regular files are allowed")


def list_members(path: Path, max_members: int, max_unpacked: int) -> list[Member]:
    """The archive's regular files, checked against the limits while reading: each member's declared size counts
    before the listing reads past its data, so a bomb is stopped at its first oversized member."""
    members: list[Member] = []
    total = 0
    packed = path.stat().st_size
    for name, size, _ in _files(path):
        total += size
        if len(members) >= max_members:
            raise TooLarge(f"the archive has more than {max_members} members (VXP_MAX_ARCHIVE_MEMBERS)")
        if total > max_unpacked:
            raise TooLarge(f"the archive unpacks to more than {max_unpacked} bytes (VXP_MAX_UNPACKED_BYTES)")
        if total > max(UNPACK_RATIO_FLOOR, MAX_UNPACK_RATIO * packed):
            raise TooLarge(f"the archive of {packed} bytes unpacks to more than {MAX_UNPACK_RATIO} times its size"
                           f" ({total} bytes or more at member {name!r}): an archive bomb, refused")
        members.append(Member(name, size))
    names = [m.name for m in members]
    if len(set(names)) != len(names):
        duplicate = next(n for n in names if names.count(n) > 1)
        raise BadInput(f"archive member {duplicate!r} appears twice")
    return members


def read_members(path: Path, wanted: set[str], max_bytes: int, limit: str) -> Iterator[tuple[str, Callable[[], bytes]]]:
    """(name, read) of the wanted members in archive order (one sequential pass, cheap for compressed tar).
    read() returns the member's bytes or raises an error naming it, so one bad member need not end the pass."""
    for name, _, opener in _files(path):
        if name in wanted:
            yield name, partial(_read, opener, name, max_bytes, limit)


def _read(opener: Callable[[], IO[bytes] | None], name: str, max_bytes: int, limit: str) -> bytes:
    """Read at most max_bytes: the size in an archive header may lie."""
    try:
        handle = opener()
        assert handle is not None  # a regular file always has data
        with handle:
            data = handle.read(max_bytes + 1)
    except MEMBER_ERRORS as err:  # e.g. a bad CRC, also what a zip member inflating past its declared size gives
        raise BadInput(f"archive member {name!r} could not be read: {err}") from None
    if len(data) > max_bytes:
        raise TooLarge(f"archive member {name!r} is larger than {max_bytes} bytes ({limit})")
    return data


def parse_csv(text: str, name: str, required: Sequence[str], optional: Sequence[str],
              parse_row: Callable[[dict[str, str | None], str, int], T]) -> list[T]:
    """The rows of a CSV with a header (places.csv, trajectory.csv), each parsed by parse_row(raw, where, line);
    missing, unknown and repeated columns, extra fields and csv faults are refused, every problem naming its line."""
    reader = csv.DictReader(io.StringIO(text))
    rows: list[T] = []
    try:
        check_columns(reader.fieldnames or [], required, optional, name)
        for raw in reader:
            line = reader.line_num  # the line the row ends on
            where = f"{name} line {line}"
            if None in raw:  # DictReader keeps the fields past the header's columns under None
                raise BadInput(f"{where}: the row has more fields than the header has columns")
            rows.append(parse_row(raw, where, line))
    except csv.Error as err:  # e.g. a field over the csv module's size limit; line_num is the line before the record
        raise BadInput(f"{name} line {reader.line_num + 1}: {err}") from None
    if not rows:
        raise BadInput(f"{name} has no rows")
    return rows


def check_columns(columns: Sequence[str], required: Sequence[str], optional: Sequence[str], name: str) -> None:
    """Refuse missing, unknown and repeated CSV columns."""
    missing = [c for c in required if c not in columns]
    if missing:
        raise BadInput(f"{name} lacks the columns {missing}; it needs {list(required)}")
    known = tuple(required) + tuple(optional)
    unknown = [c for c in columns if c not in known]
    if unknown:
        raise BadInput(f"{name} has unknown columns {unknown}; it may have {list(known)}")
    twice = [c for c in known if list(columns).count(c) > 1]
    if twice:
        raise BadInput(f"{name} has the columns {twice} more than once")


def parse_manifest(text: str, members: set[str]) -> list[Row]:
    """Rows of places.csv; every problem names its line."""
    return parse_csv(text, MANIFEST_NAME, REQUIRED_COLUMNS, OPTIONAL_COLUMNS, partial(_row, members=members))


def _row(raw: dict[str, str | None], where: str, line: int, members: set[str]) -> Row:
    file = (raw.get("file") or "").strip()
    if not file:
        raise BadInput(f"{where}: file is empty")
    try:
        file = safe_name(file)
    except BadInput as err:
        raise BadInput(f"{where}: {err.message}") from None
    if file not in members:
        directory = any(m.startswith(file + "/") for m in members)
        raise BadInput(f"{where}: file {file!r} is {'a directory' if directory else 'not in the archive'}")
    return Row(line, file, parse_pose(raw, where, REQUIRED_COLUMNS), parse_tags(raw.get("tags"), where))


def parse_pose(raw: dict[str, str | None], where: str, required: Sequence[str]) -> Pose:
    """A CSV row's northing, easting, height, yaw and timestamp (those in `required` must be given), checked."""
    values: dict[str, float | None] = {}
    for name in ("northing", "easting", "height", "yaw", "timestamp"):
        text = (raw.get(name) or "").strip()
        if not text:
            if name in required:
                raise BadInput(f"{where}: {name} is empty")
            values[name] = None
            continue
        try:
            values[name] = float(text)
        except ValueError:
            raise BadInput(f"{where}: {name} {text!r} is not a number") from None
    try:
        return check_pose(Pose(**values))  # type: ignore[arg-type]
    except BadInput as err:  # NaN, infinite or beyond MAX_COORDINATE_M
        raise BadInput(f"{where}: {err.message}") from None


def parse_tags(text: str | None, where: str) -> dict[str, str]:
    """Tags are a JSON object of strings, e.g. {"run": "2019-01-10", "weather": "rain"}."""
    if text is None or not text.strip():
        return {}
    try:
        tags = json.loads(text)
    except json.JSONDecodeError as err:
        raise BadInput(f"{where}: tags are not JSON ({err.msg})") from None
    except RecursionError:
        raise BadInput(f"{where}: tags are nested too deeply") from None
    if not isinstance(tags, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in tags.items()):
        raise BadInput(f'{where}: tags must be a JSON object of strings, e.g. {{"run": "a"}}')
    return tags


def inspect_archive(path: Path, max_members: int, max_unpacked: int) -> list[Row]:
    """Validate the archive's listing and manifest; returns the rows to add."""
    members = list_members(path, max_members, max_unpacked)
    names = {m.name for m in members}
    if MANIFEST_NAME not in names:
        raise BadInput(f"the archive has no {MANIFEST_NAME} at its root")
    return parse_manifest(read_text_member(path, MANIFEST_NAME, MAX_MANIFEST_BYTES), names - {MANIFEST_NAME})


def read_text_member(path: Path, name: str, max_bytes: int) -> str:
    """A member the listing has (a manifest) as UTF-8 text; the pass over the archive ends there."""
    with closing(read_members(path, {name}, max_bytes, f"the limit for {name}")) as reading:
        _, read = next(reading)
        return utf8_text(read(), name)


def utf8_text(data: bytes, name: str) -> str:
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise BadInput(f"{name} is not UTF-8 text") from None
