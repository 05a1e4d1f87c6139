"""Uploaded files to arrays: images (JPEG, PNG) and point clouds (LAS/LAZ, PLY, PCD, .npy, headerless .bin).

The format is detected from the bytes (magic numbers), not the file name. Every parser checks sizes against the
bytes actually present before allocating, so a lying header is refused, not obeyed. A cloud comes back as float64
[N, 3] or [N, 4] (x, y, z[, intensity]) in the file's own coordinates, never narrowed to float32 (a georeferenced
tile at easting 635,000 m / northing 5,000,000 m would lose decimetres), with `precision`, the worst-case step
between representable coordinates of the file in its units (metres): LAS/LAZ the largest header scale; binary data
the spacing of its coordinate type at the largest |coordinate| (float32: max|v| * 2**-23, float64 likewise,
integers 1); ASCII PLY/PCD the coarser of that (for the declared type) and of the significant digits actually
written (open3d writes 6 into an ASCII PLY: 10 m at a northing of 5,000,000 m).

Files that declare their fields use them, whatever layout is asked for: LAS/LAZ (intensity normalised to [0, 1],
uint16 / 65535), PLY (properties x, y, z and, optionally, `intensity` or CloudCompare's `scalar_Intensity`), PCD
(fields x, y, z and optionally `intensity`), .npy (N x 3 or N x 4). Intensity is optional: without it the cloud
is N x 3.

Headerless .bin files (format "bin") have no magic and no header; a point layout says what a record holds, all
little-endian float32: `xyzi` (16 bytes a point: KITTI Velodyne x, y, z, reflectance), `xyzir` (20 bytes: nuScenes
LIDAR_TOP x, y, z, intensity, ring; the ring is dropped) and `xyz` (12 bytes). A declared layout is used as
declared (its record size must divide the length; values must be finite). Layout `auto` decides from the bytes,
and refuses rather than guesses, because a wrong layout still yields finite numbers and a garbage descriptor:

1. Candidates are the layouts whose record size divides the byte length. None: UnsupportedFormat (415).
2. Each candidate's columns are checked over the whole file (vectorised; reductions over a float32 view):
   - *not point data*: a value is NaN or infinite or beyond 1e12 in magnitude;
   - *contradicted*: |x|, |y| or |z| reaches 1e5, or the signature columns are out of range: xyzi's 4th column
     outside [0, 255] (reflectance in [0, 1] or 8-bit intensity in [0, 255]); xyzir's 4th column outside
     [0, 255] or its 5th not integral in [0, 255] (a ring index);
   - *singled out*: not contradicted and the signature column stands apart from the coordinates: for xyzi,
     x, y, z do not all lie in the 4th column's range ([0, 1] if it fits there, else [0, 255]); for xyzir, x, y, z
     are not all integers in [0, 255]. (Read with the wrong record size, the signature column is a mix of every
     column of the true layout, so it only fits the signature when the coordinates do too.)
   - *possible*: neither (xyz has no signature and is never singled out; a signature that does not stand apart).
3. Exactly one candidate singled out: that layout (a KITTI scan of N = 3k points is also 12-byte aligned; xyz
   is then possible, xyzi singled out, and xyzi wins).
4. Otherwise, a single candidate by length that is not contradicted (singled out or possible): that layout.
5. Otherwise, every candidate not point data: UnsupportedFormat (415); else AmbiguousLayout (422), naming the file,
   its length, each candidate with its verdict, and how to declare the layout.
"""

from __future__ import annotations

import io
import math
import struct
import warnings
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from PIL import Image, UnidentifiedImageError

from service.errors import BadInput, TooLarge, UnsupportedFormat
from service.las import check_header

Modality = Literal["image", "cloud"]
# Given an image's width and height in the file, the smallest width and height its user needs (see decode).
ImageSize = Callable[[int, int], tuple[int, int]]
Layout = Literal["auto", "xyzi", "xyzir", "xyz"]
LAYOUTS: tuple[Layout, ...] = ("auto", "xyzi", "xyzir", "xyz")

_COLUMNS = {"xyzi": 4, "xyzir": 5, "xyz": 3}  # float32 values a record; the record size is 4 x that
_AUTO_MAX_COORD = 1e5  # metres: auto accepts sensor-frame and local-frame scans, not georeferenced float32
_NOT_POINTS = 1e12  # beyond any coordinate in any unit: the bytes are not float32 points in this layout
_DECLARE = "declare it with the point_layout form field (xyzi, xyzir or xyz) or the map's point_layout"
_FORMATS = (
    "expected JPEG, PNG, LAS/LAZ, PLY, PCD, .npy or a headerless little-endian float32 .bin"
    " (xyzi 16, xyzir 20 or xyz 12 bytes a point)"
)


class AmbiguousLayout(BadInput):
    """A headerless point file whose layout cannot be told from its bytes: the client must declare it."""


@dataclass(frozen=True)
class Decoded:
    """An uploaded file as an array: image uint8 [H, W, 3] RGB, or cloud float64 [N, 3|4] (x, y, z[, intensity]).

    `layout` is the point layout used for a headerless .bin (else None); `precision` the worst-case coordinate
    step of the file in its units (0 for images). An image's `source_size` is its width and height in the file and
    `scale` the array's pixels per file pixel: 1, or 1/2, 1/4, 1/8 for a JPEG decoded at a reduced DCT scale.
    """

    modality: Modality
    format: str
    array: np.ndarray
    layout: str | None = None
    precision: float = 0.0
    source_size: tuple[int, int] | None = None
    scale: float = 1.0


@dataclass(frozen=True)
class Limits:
    max_points: int
    max_image_pixels: int


def decode(data: bytes, limits: Limits, name: str = "file", layout: str = "auto",
           image_size: ImageSize | None = None) -> Decoded:
    """Detect the format of `data` from its content and parse it; errors name `name` and the problem.

    `layout` (one of LAYOUTS) applies to headerless .bin files only; other formats use the fields they declare.
    `image_size`, given, says how small a JPEG may be decoded: libjpeg then scales it in the DCT (draft mode) by the
    largest of 1/2, 1/4, 1/8 that keeps both sides at or above the size it returns for the file's size, several
    times cheaper than a full decode of a photo far larger than the encoder's input. Other images decode whole.
    """
    check_layout(layout, name)
    if not data:
        raise BadInput(f"{name} is empty")
    fmt = _magic(data)
    if fmt in ("jpeg", "png"):
        rgb, source_size, scale = _image(data, limits, name, image_size if fmt == "jpeg" else None)
        return Decoded("image", fmt, rgb, source_size=source_size, scale=scale)
    if fmt is None:
        chosen = _choose_layout(data, limits.max_points, name) if layout == "auto" else layout
        return _headerless(data, chosen, limits.max_points, name)
    parser = {"las": _las, "ply": _ply, "pcd": _pcd, "npy": _npy}[fmt]
    label = f"{name} ({fmt.upper()})"
    try:
        points, dtypes, step = parser(data, limits.max_points)
    except TooLarge as err:
        raise TooLarge(f"{label}: {err.message}") from None
    except (ValueError, TypeError, IndexError, EOFError, OSError, UnicodeDecodeError) as err:
        raise BadInput(f"{name} is not a valid {fmt.upper()} point cloud: {err}") from None
    points = check_cloud(points, limits.max_points, label)
    return Decoded("cloud", fmt, points, None, _precision(points, dtypes, step))


def check_layout(layout: str, where: str = "point_layout") -> str:
    if layout not in LAYOUTS:
        raise BadInput(f"{where}: unknown point layout {layout!r}; expected one of {', '.join(LAYOUTS)}")
    return layout


def detect(data: bytes, name: str = "file") -> str:
    """The format name of `data` by magic number; "bin" for headerless data whose length fits a point layout."""
    fmt = _magic(data)
    if fmt is not None:
        return fmt
    if not _candidates(len(data)):
        raise UnsupportedFormat(f"{name}: unrecognised file format ({len(data)} bytes): {_FORMATS}")
    return "bin"


def check_cloud(points: np.ndarray, max_points: int, name: str) -> np.ndarray:
    """Validate an N x 3|4 array (non-empty, finite, within the limit) and return it as C-contiguous float64."""
    if points.ndim != 2 or points.shape[1] not in (3, 4):
        raise BadInput(f"{name}: a point cloud must be N x 3 or N x 4, got shape {list(points.shape)}")
    if points.shape[0] == 0:
        raise BadInput(f"{name}: the point cloud is empty")
    if points.shape[0] > max_points:
        raise TooLarge(f"{name}: {points.shape[0]} points exceed the limit of {max_points} (VXP_MAX_POINTS)")
    points = np.ascontiguousarray(points, dtype=np.float64)
    if not np.isfinite(points).all():
        raise BadInput(f"{name}: the point cloud has NaN or infinite coordinates")
    low, high = points[:, :3].min(axis=0), points[:, :3].max(axis=0)
    if points.shape[0] > 1 and (low == high).all():  # zeros read as points, or a placeholder: no shape at all
        where = ", ".join(f"{v:g}" for v in low)
        raise BadInput(f"{name}: all {points.shape[0]} points lie at one location ({where}); not a point cloud")
    return points


def _magic(data: bytes) -> str | None:
    if data.startswith(b"\xff\xd8\xff"):
        return "jpeg"
    if data.startswith(b"\x89PNG\r\n\x1a\n"):
        return "png"
    if data.startswith(b"LASF"):
        return "las"
    if data.startswith((b"ply\n", b"ply\r\n")):
        return "ply"
    if data.startswith(b"\x93NUMPY"):
        return "npy"
    head = data[:256].lstrip()
    if head.startswith(b"# .PCD") or (head.startswith(b"VERSION") and b"FIELDS" in data[:1024]):
        return "pcd"
    return None


# --- images ---------------------------------------------------------------------------------------------------


def _image(data: bytes, limits: Limits, name: str, image_size: ImageSize | None
           ) -> tuple[np.ndarray, tuple[int, int], float]:
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            return _decode_image(data, limits, name, image_size)
    except (Image.DecompressionBombError, Image.DecompressionBombWarning) as err:
        raise TooLarge(f"{name}: {err}") from None


def _decode_image(data: bytes, limits: Limits, name: str, image_size: ImageSize | None
                  ) -> tuple[np.ndarray, tuple[int, int], float]:
    try:
        with Image.open(io.BytesIO(data)) as image:
            # The header's size is checked before decoding, so a small file cannot expand into a huge bitmap.
            width, height = image.size
            if width * height > limits.max_image_pixels:
                raise TooLarge(
                    f"{name}: {width} x {height} pixels exceed the limit of {limits.max_image_pixels}"
                    " (VXP_MAX_IMAGE_PIXELS)"
                )
            if image.format == "PNG":
                _check_png_data(data, name, width, height)
            scale = 1.0
            if image_size is not None and width and height:
                drafted = image.draft("RGB", image_size(width, height))
                if drafted is not None:  # the file's extent in the reduced image's pixels: (0, 0, W / k, H / k)
                    scale = drafted[1][2] / width
            rgb = np.asarray(image.convert("RGB"))
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as err:
        raise BadInput(f"{name} could not be decoded as an image: {err}") from None
    if rgb.shape[0] == 0 or rgb.shape[1] == 0:
        raise BadInput(f"{name}: the image has no pixels")
    return rgb, (width, height), scale


_PNG_CHANNELS = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}  # colour type -> samples a pixel
_ADAM7 = ((0, 0, 8, 8), (4, 0, 8, 8), (0, 4, 4, 8), (2, 0, 4, 4), (0, 2, 2, 4), (1, 0, 2, 2), (0, 1, 1, 2))


def _check_png_data(data: bytes, name: str, width: int, height: int) -> None:
    """Refuse a PNG whose image data inflates to fewer bytes than its pixels need: PIL decodes such a file (a
    complete zlib stream of a few rows) without a word and leaves the other rows black. The inflated bytes are
    counted in bounded pieces, never held; counting stops once the image's share is reached."""
    depth, colour, interlace = data[24], data[25], data[28]  # IHDR, which PIL has just read
    bits = depth * _PNG_CHANNELS.get(colour, 4)
    passes = _ADAM7 if interlace else ((0, 0, 1, 1),)
    needed = 0
    for x0, y0, dx, dy in passes:
        columns, rows = -(-max(width - x0, 0) // dx), -(-max(height - y0, 0) // dy)
        if columns and rows:
            needed += rows * (1 + -(-columns * bits // 8))
    inflate, inflated, position = zlib.decompressobj(), 0, 8
    while position + 8 <= len(data) and inflated < needed and not inflate.eof:
        length, kind = struct.unpack_from(">I4s", data, position)
        position += 8
        if kind == b"IDAT":
            pending = data[position:position + length]
            while pending and inflated < needed and not inflate.eof:
                try:
                    inflated += len(inflate.decompress(pending, 1 << 20))
                except zlib.error as err:
                    raise BadInput(f"{name} could not be decoded as an image: {err}") from None
                pending = inflate.unconsumed_tail
        position += length + 4  # the payload and its CRC
    if inflated < needed:
        raise BadInput(f"{name}: the PNG's image data ends after {inflated} of the {needed} bytes its {width} x"
                       f" {height} pixels need; the file is truncated")


# --- headerless .bin ------------------------------------------------------------------------------------------


def _candidates(length: int) -> list[str]:
    return [layout for layout, columns in _COLUMNS.items() if length > 0 and length % (4 * columns) == 0]


def _records(data: bytes, layout: str) -> np.ndarray:
    return np.frombuffer(data, dtype="<f4").reshape(-1, _COLUMNS[layout])


def _headerless(data: bytes, layout: str, max_points: int, name: str) -> Decoded:
    label = f"{name} (BIN {layout})"
    size = 4 * _COLUMNS[layout]
    if len(data) % size:
        raise BadInput(f"{name}: {len(data)} bytes is not a whole number of {layout} points ({size} bytes each)")
    records = _records(data, layout)  # a view of the bytes: check_cloud refuses too many points before copying
    points = check_cloud(records[:, :4], max_points, label)  # xyzir: the ring is dropped
    return Decoded("cloud", "bin", points, layout, _precision(points, [records.dtype] * 3))


def _choose_layout(data: bytes, max_points: int, name: str) -> str:
    """The layout of a headerless file by the rule of the module docstring, or an error saying why not."""
    candidates = _candidates(len(data))
    if not candidates:
        raise UnsupportedFormat(f"{name}: unrecognised file format ({len(data)} bytes): {_FORMATS}")
    fewest = len(data) // (4 * max(_COLUMNS[c] for c in candidates))
    if fewest > max_points:  # every reading holds too many points: refused before reading the values
        raise TooLarge(f"{name} (BIN): {fewest} points or more exceed the limit of {max_points} (VXP_MAX_POINTS)")
    verdicts = {layout: _assess(_records(data, layout), layout) for layout in candidates}
    singled = [layout for layout, (verdict, _) in verdicts.items() if verdict == "singled out"]
    if len(singled) == 1:
        return singled[0]
    if len(candidates) == 1 and verdicts[candidates[0]][0] == "possible":
        return candidates[0]
    reasons = "; ".join(f"{layout} ({4 * _COLUMNS[layout]} bytes a point): {why}"
                        for layout, (_, why) in verdicts.items())
    if all(verdict == "not point data" for verdict, _ in verdicts.values()):
        raise UnsupportedFormat(
            f"{name}: unrecognised file format ({len(data)} bytes, headerless but no float32 point layout reads"
            f" as points: {reasons}): {_FORMATS}"
        )
    raise AmbiguousLayout(
        f"{name}: cannot tell the point layout of a headerless file of {len(data)} bytes; candidates: {reasons};"
        f" {_DECLARE}"
    )


def _assess(records: np.ndarray, layout: str) -> tuple[str, str]:
    """(verdict, reason) of reading `records` as `layout`: not point data, contradicted, singled out or possible."""
    with np.errstate(invalid="ignore", over="ignore"):  # NaN and infinities are the answer here, not a fault
        # Column by column: a strided reduction is several times faster than min(axis=0) over rows of 3 to 5.
        low = np.array([records[:, c].min() for c in range(records.shape[1])], dtype=np.float64)
        high = np.array([records[:, c].max() for c in range(records.shape[1])], dtype=np.float64)
    if not (np.isfinite(low).all() and np.isfinite(high).all()):
        return "not point data", "NaN or infinite values"
    reach = max(np.abs(low).max(), np.abs(high).max())
    if reach > _NOT_POINTS:
        return "not point data", f"values reach {reach:.3g}"
    coord = max(np.abs(low[:3]).max(), np.abs(high[:3]).max())
    if coord >= _AUTO_MAX_COORD:
        return "contradicted", f"|x|, |y|, |z| reach {coord:.3g}, auto reads only below {_AUTO_MAX_COORD:.0e}"
    if layout == "xyz":
        return "possible", "x, y, z plausible, no column signature"
    if low[3] < 0 or high[3] > 255:
        return "contradicted", f"4th column spans [{low[3]:.3g}, {high[3]:.3g}], not an intensity in [0, 255]"
    if layout == "xyzir":
        ring = records[:, 4]
        if low[4] < 0 or high[4] > 255 or not np.array_equal(ring, np.floor(ring)):
            return "contradicted", "5th column is not an integral ring index in [0, 255]"
        xyz = records[:, :3]
        if low[:3].min() >= 0 and high[:3].max() <= 255 and np.array_equal(xyz, np.floor(xyz)):
            return "possible", "ring column in [0, 255] but x, y, z are integers in [0, 255] too"
        return "singled out", "4th column in [0, 255], 5th an integral ring index"
    top = 1.0 if high[3] <= 1 else 255.0
    if low[:3].min() >= 0 and high[:3].max() <= top:
        return "possible", f"4th column in [0, {top:g}] but x, y, z lie there too"
    return "singled out", f"4th column in [0, {top:g}]"


# --- precision ------------------------------------------------------------------------------------------------


def _step(dtype: np.dtype, magnitude: float) -> float:
    """The spacing of `dtype` at `magnitude`: the coarsest step of a coordinate stored in that type."""
    if dtype.kind == "f":
        return float(np.spacing(np.abs(dtype.type(magnitude))))
    return 1.0


def _precision(points: np.ndarray, dtypes: Sequence[np.dtype], step: float = 0.0) -> float:
    """The worst-case step of the x, y, z of a checked cloud stored as `dtypes`, and no finer than `step`."""
    steps = [_step(dtype, float(np.abs(points[:, axis]).max())) for axis, dtype in enumerate(dtypes)]
    return max([step, *steps])


def _text_step(tokens: Sequence[str], magnitude: float) -> float:
    """The step of numbers written as text, at `magnitude`: a writer keeps P significant digits (%g) or a fixed
    number of decimals (%f, where the largest numbers carry the most digits); either way the most significant
    digits any token carries, P, puts the step at the largest magnitude M at 10 ** (floor(log10 M) + 1 - P).
    open3d's ASCII PLY (6 digits: 5e+06 for a northing of 5,000,022 m) gives 10 m; %.3f gives 0.001."""
    digits = max((len(t.lower().partition("e")[0].lstrip("+-").replace(".", "").lstrip("0")) for t in set(tokens)),
                 default=0)
    if digits == 0 or not 0 < magnitude < np.inf:  # all zeros, or non-finite values the check refuses
        return 0.0
    return 10.0 ** (math.floor(math.log10(magnitude)) + 1 - digits)


def _ascii_table(body: bytes, count: int, width: int, what: str) -> list[list[str]]:
    if count * 2 * width > len(body) + 1:  # a value takes a digit and a separator at least
        raise ValueError(f"the header announces {count} {what} of {width} values, more than the {len(body)} bytes of"
                         " text can hold")
    rows = body.decode("ascii").split("\n", count)[:count]
    if len(rows) < count:
        raise ValueError(f"the header announces {count} {what}, the file holds {len(rows)}")
    table = [row.split()[:width] for row in rows]
    if any(len(row) != width for row in table):
        raise ValueError(f"the {what} rows do not match the {width} values the header declares")
    return table


def _ascii_columns(table: list[list[str]], indices: list[int]) -> tuple[np.ndarray, float]:
    """The columns `indices` of an ASCII table as float64, and the text step of the first three (x, y, z)."""
    points = np.array([[row[i] for i in indices] for row in table], dtype=np.float64)
    tokens = [row[i] for row in table for i in indices[:3]]
    magnitude = float(np.abs(points[:, :3]).max()) if len(points) else 0.0
    return points, _text_step(tokens, magnitude)


# --- formats with a header ------------------------------------------------------------------------------------

# A parser's result: the points (N x 3|4, any numeric dtype), the stored types of x, y, z (for the precision) and
# a step the precision is no finer than (LAS: the largest scale; ASCII: the step of the digits written).
_Parsed = tuple[np.ndarray, list[np.dtype], float]


def _intensity_field(names: Sequence[str]) -> str | None:
    """The intensity field: `intensity` (any case), else CloudCompare's `scalar_Intensity` (any case)."""
    for wanted in ("intensity", "scalar_intensity"):
        for field in names:
            if field.lower() == wanted:
                return field
    return None


def _npy(data: bytes, max_points: int) -> _Parsed:
    buffer = io.BytesIO(data)
    version = np.lib.format.read_magic(buffer)
    # The header alone first: shape and dtype are checked before anything is allocated.
    read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
    shape, _, dtype = read_header(buffer)
    if len(shape) != 2 or shape[1] not in (3, 4):
        raise ValueError(f"array of shape {list(shape)}, expected N x 3 or N x 4")
    if dtype.kind not in "fiu":
        raise ValueError(f"array of dtype {dtype}, expected numbers")
    _check_count(shape[0], max_points)
    needed = int(np.prod(shape)) * dtype.itemsize
    if len(data) - buffer.tell() < needed:
        raise ValueError(f"the header announces shape {list(shape)} ({needed} bytes), the file has fewer")
    return np.load(io.BytesIO(data), allow_pickle=False), [dtype] * 3, 0.0


_LAZ_PIECE = 1 << 20  # points a LAZ file is decompressed at a time


def _las(data: bytes, max_points: int) -> _Parsed:
    import laspy
    import lazrs

    checked = check_header(data)  # every count and offset against the file's size, before laspy trusts them
    _check_count(checked.point_count, max_points)
    # LAZ packs its points, so its count cannot be checked against the size: read in pieces, memory grows only with
    # the points the file really holds (one read would allocate the announced count up front).
    step = _LAZ_PIECE if checked.compressed else max(checked.point_count, 1)
    pieces: list[np.ndarray] = []
    try:
        with laspy.open(io.BytesIO(data)) as reader:
            for start in range(0, checked.point_count, step):
                points = reader.read_points(min(step, checked.point_count - start))
                # x, y, z are offset + scale * int32 in float64: exact to the scale, whatever the magnitude.
                pieces.append(np.stack([np.asarray(points.x), np.asarray(points.y), np.asarray(points.z),
                                        np.asarray(points.intensity, dtype=np.float64) / 65535.0], axis=1))
                if len(points) < min(step, checked.point_count - start):
                    break
    except (laspy.errors.LaspyException, lazrs.LazrsError) as err:
        raise ValueError(str(err)) from None
    cloud = np.concatenate(pieces) if pieces else np.zeros((0, 4))
    if len(cloud) != checked.point_count:
        raise ValueError(f"the header announces {checked.point_count} points, the file holds {len(cloud)}")
    factors = np.array([checked.horizontal_unit[1]] * 2 + [checked.vertical_unit[1]])  # to metres
    if (factors != 1.0).any():
        cloud[:, :3] *= factors
    return cloud, [], float(np.max(np.abs(np.array(checked.scales) * factors)))


_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2", "ushort": "u2",
    "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4", "float": "f4", "float32": "f4",
    "double": "f8", "float64": "f8",
}


def _ply(data: bytes, max_points: int) -> _Parsed:
    end = data.find(b"end_header")
    if end < 0:
        raise ValueError("no end_header line")
    body_start = data.index(b"\n", end) + 1
    lines = data[:end].decode("ascii").splitlines()
    fmt = ""
    elements: list[tuple[str, int, list[tuple[str, str]]]] = []
    for line in lines[1:]:
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format":
            fmt = words[1]
        elif words[0] == "element":
            elements.append((words[1], int(words[2]), []))
        elif words[0] == "property":
            if not elements:
                raise ValueError("property before any element")
            if words[1] == "list":
                if elements[-1][0] == "vertex":
                    raise ValueError("list properties in the vertex element are not supported")
                continue  # faces and other elements come after the vertices and are not read
            if words[1] not in _PLY_TYPES:
                raise ValueError(f"unknown property type {words[1]!r}")
            elements[-1][2].append((words[2], _PLY_TYPES[words[1]]))
    if not elements or elements[0][0] != "vertex":
        raise ValueError("the first element must be 'vertex'")
    _, count, props = elements[0]
    _check_count(count, max_points)
    names = [name for name, _ in props]
    for axis in ("x", "y", "z"):
        if axis not in names:
            raise ValueError(f"vertex has no property {axis!r}")
    intensity = _intensity_field(names)
    columns = ["x", "y", "z"] + ([intensity] if intensity else [])
    order = "<" if fmt in ("ascii", "binary_little_endian") else ">"
    types = dict(props)
    coord_dtypes = [np.dtype(order + types[axis]) for axis in ("x", "y", "z")]
    body = data[body_start:]
    if fmt == "ascii":
        table = _ascii_table(body, count, len(props), "vertices")
        points, text_step = _ascii_columns(table, [names.index(c) for c in columns])
        return points, coord_dtypes, text_step
    if fmt not in ("binary_little_endian", "binary_big_endian"):
        raise ValueError(f"unknown format {fmt!r}")
    dtype = np.dtype([(name, order + code) for name, code in props])
    if len(body) < count * dtype.itemsize:
        raise ValueError(
            f"the header announces {count} vertices ({count * dtype.itemsize} bytes), the body has {len(body)}"
        )
    table = np.frombuffer(body, dtype=dtype, count=count)
    return np.stack([table[c].astype(np.float64) for c in columns], axis=1), coord_dtypes, 0.0


def _pcd(data: bytes, max_points: int) -> _Parsed:
    header: dict[str, list[str]] = {}
    offset = 0
    while True:
        newline = data.find(b"\n", offset)
        if newline < 0:
            raise ValueError("the header has no DATA line")
        line = data[offset:newline].decode("ascii").strip()
        offset = newline + 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        header[key.upper()] = values
        if key.upper() == "DATA":
            break
    for key in ("FIELDS", "SIZE", "TYPE", "POINTS"):
        if key not in header:
            raise ValueError(f"the header has no {key} line")
    names, sizes, types = header["FIELDS"], [int(s) for s in header["SIZE"]], header["TYPE"]
    counts = [int(c) for c in header.get("COUNT", ["1"] * len(names))]
    if not len(names) == len(sizes) == len(types) == len(counts):
        raise ValueError("FIELDS, SIZE, TYPE and COUNT differ in length")
    count = int(header["POINTS"][0])
    _check_count(count, max_points)
    for axis in ("x", "y", "z"):
        if axis not in names:
            raise ValueError(f"no field {axis!r}")
    kinds = {"F": "f", "I": "i", "U": "u"}
    if any(t not in kinds for t in types):
        raise ValueError(f"unknown TYPE in {types}")
    field_dtypes = [np.dtype(f"<{kinds[t]}{s}") for t, s in zip(types, sizes)]
    intensity = _intensity_field(names)
    columns = ["x", "y", "z"] + ([intensity] if intensity else [])
    coord_dtypes = [field_dtypes[names.index(axis)] for axis in ("x", "y", "z")]
    mode = header["DATA"][0].lower()
    body = data[offset:]
    if mode == "ascii":
        table = _ascii_table(body, count, sum(counts), "points")
        starts = np.cumsum([0, *counts[:-1]])
        points, text_step = _ascii_columns(table, [int(starts[names.index(c)]) for c in columns])
        return points, coord_dtypes, text_step
    if mode != "binary":
        raise ValueError(f"DATA {mode} is not supported (use ascii or binary)")
    dtype = np.dtype([(n, d, (c,)) for n, d, c in zip(names, field_dtypes, counts)])
    if len(body) < count * dtype.itemsize:
        raise ValueError(f"POINTS is {count} ({count * dtype.itemsize} bytes), the body has {len(body)}")
    table = np.frombuffer(body, dtype=dtype, count=count)
    return np.stack([table[c][:, 0].astype(np.float64) for c in columns], axis=1), coord_dtypes, 0.0


def _check_count(count: int, max_points: int) -> None:
    if count < 0:
        raise ValueError(f"negative point count {count}")
    if count > max_points:
        raise TooLarge(f"{count} points exceed the limit of {max_points} (VXP_MAX_POINTS)")
