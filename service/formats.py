"""Uploaded files to arrays: images (JPEG, PNG) and point clouds (LAS/LAZ, PLY, PCD, .npy, KITTI .bin).

The format is detected from the bytes (magic numbers), not the file name; KITTI .bin has no magic, so it is the
fallback for headerless data whose length is a multiple of 16 bytes (float32 x, y, z, intensity). Every parser
checks sizes against the bytes actually present before allocating, so a lying header is refused, not obeyed.
"""

from __future__ import annotations

import io
import warnings
from dataclasses import dataclass
from typing import Literal

import numpy as np
from PIL import Image, UnidentifiedImageError

from service.errors import BadInput, TooLarge, UnsupportedFormat

Modality = Literal["image", "cloud"]


@dataclass(frozen=True)
class Decoded:
    """An uploaded file as an array: image uint8 [H, W, 3] RGB, or cloud float32 [N, 3|4]."""

    modality: Modality
    format: str
    array: np.ndarray


@dataclass(frozen=True)
class Limits:
    max_points: int
    max_image_pixels: int


def decode(data: bytes, limits: Limits, name: str = "file") -> Decoded:
    """Detect the format of `data` from its content and parse it; errors name `name` and the problem."""
    if not data:
        raise BadInput(f"{name} is empty")
    fmt = detect(data)
    if fmt in ("jpeg", "png"):
        return Decoded("image", fmt, _image(data, limits, name))
    parser = {"las": _las, "ply": _ply, "pcd": _pcd, "npy": _npy, "kitti": _kitti}[fmt]
    try:
        points = parser(data, limits.max_points)
    except (ValueError, TypeError, IndexError, EOFError, OSError, UnicodeDecodeError) as err:
        raise BadInput(f"{name} is not a valid {fmt.upper()} point cloud: {err}") from None
    return Decoded("cloud", fmt, check_cloud(points, limits.max_points, f"{name} ({fmt.upper()})"))


def detect(data: bytes) -> str:
    """The format name of `data` by magic number; KITTI .bin as the headerless fallback."""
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
    if head.startswith(b"# .PCD") or head.startswith(b"VERSION") and b"FIELDS" in data[:1024]:
        return "pcd"
    if len(data) % 16 == 0 and _plausible_kitti(data):
        return "kitti"
    raise UnsupportedFormat(
        "unrecognised file format: expected JPEG, PNG, LAS/LAZ, PLY, PCD, .npy or KITTI .bin (float32 x, y, z, i)"
    )


def check_cloud(points: np.ndarray, max_points: int, name: str) -> np.ndarray:
    """Validate an N x 3|4 array (non-empty, finite, within the limit) and return it as float32."""
    if points.ndim != 2 or points.shape[1] not in (3, 4):
        raise BadInput(f"{name}: a point cloud must be N x 3 or N x 4, got shape {list(points.shape)}")
    if points.shape[0] == 0:
        raise BadInput(f"{name}: the point cloud is empty")
    if points.shape[0] > max_points:
        raise TooLarge(f"{name}: {points.shape[0]} points exceed the limit of {max_points} (VXP_MAX_POINTS)")
    points = np.ascontiguousarray(points, dtype=np.float32)
    if not np.isfinite(points).all():
        raise BadInput(f"{name}: the point cloud has NaN or infinite coordinates")
    return points


def _image(data: bytes, limits: Limits, name: str) -> np.ndarray:
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            return _decode_image(data, limits, name)
    except (Image.DecompressionBombError, Image.DecompressionBombWarning) as err:
        raise TooLarge(f"{name}: {err}") from None


def _decode_image(data: bytes, limits: Limits, name: str) -> np.ndarray:
    try:
        with Image.open(io.BytesIO(data)) as image:
            # The header's size is checked before decoding, so a small file cannot expand into a huge bitmap.
            width, height = image.size
            if width * height > limits.max_image_pixels:
                raise TooLarge(
                    f"{name}: {width} x {height} pixels exceed the limit of {limits.max_image_pixels}"
                    " (VXP_MAX_IMAGE_PIXELS)"
                )
            rgb = np.asarray(image.convert("RGB"))
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as err:
        raise BadInput(f"{name} could not be decoded as an image: {err}") from None
    if rgb.shape[0] == 0 or rgb.shape[1] == 0:
        raise BadInput(f"{name}: the image has no pixels")
    return rgb


def _plausible_kitti(data: bytes) -> bool:
    """Headerless float32 x4 is accepted only if its first values are finite, sane metric coordinates."""
    sample = np.frombuffer(data[: 16 * 256], dtype="<f4").reshape(-1, 4)
    return bool(np.isfinite(sample).all() and (np.abs(sample[:, :3]) < 1e5).all())


def _kitti(data: bytes, max_points: int) -> np.ndarray:
    _check_count(len(data) // 16, max_points)
    return np.frombuffer(data, dtype="<f4").reshape(-1, 4)


def _npy(data: bytes, max_points: int) -> np.ndarray:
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
    return np.load(io.BytesIO(data), allow_pickle=False)


def _las(data: bytes, max_points: int) -> np.ndarray:
    import laspy
    import lazrs

    try:
        with laspy.open(io.BytesIO(data)) as reader:
            header = reader.header
            _check_count(header.point_count, max_points)
            compressed = header.are_points_compressed
            if not compressed:
                needed = header.offset_to_point_data + header.point_count * header.point_format.size
                if needed > len(data):
                    raise ValueError(
                        f"the header announces {header.point_count} points ({needed} bytes) but the file has"
                        f" {len(data)} bytes"
                    )
            points = reader.read_points(header.point_count)
    except (laspy.errors.LaspyException, lazrs.LazrsError) as err:
        raise ValueError(str(err)) from None
    if len(points) != header.point_count:
        raise ValueError(f"the header announces {header.point_count} points, the file holds {len(points)}")
    xyz = np.stack([np.asarray(points.x), np.asarray(points.y), np.asarray(points.z)], axis=1)
    intensity = np.asarray(points.intensity, dtype=np.float64)[:, None] / 65535.0
    return np.hstack([xyz, intensity])


_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2", "ushort": "u2",
    "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4", "float": "f4", "float32": "f4",
    "double": "f8", "float64": "f8",
}


def _ply(data: bytes, max_points: int) -> np.ndarray:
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
    columns = ["x", "y", "z"] + (["intensity"] if "intensity" in names else [])
    body = data[body_start:]
    if fmt == "ascii":
        rows = body.decode("ascii").split("\n", count)[:count]
        if len(rows) < count:
            raise ValueError(f"the header announces {count} vertices, the file holds {len(rows)}")
        table = np.array([row.split()[: len(props)] for row in rows], dtype=np.float64)
        if table.shape != (count, len(props)):
            raise ValueError("vertex rows do not match the properties")
        return table[:, [names.index(c) for c in columns]]
    if fmt not in ("binary_little_endian", "binary_big_endian"):
        raise ValueError(f"unknown format {fmt!r}")
    order = "<" if fmt == "binary_little_endian" else ">"
    dtype = np.dtype([(name, order + code) for name, code in props])
    if len(body) < count * dtype.itemsize:
        raise ValueError(f"the header announces {count} vertices ({count * dtype.itemsize} bytes), the body has {len(body)}")
    table = np.frombuffer(body, dtype=dtype, count=count)
    return np.stack([table[c].astype(np.float64) for c in columns], axis=1)


def _pcd(data: bytes, max_points: int) -> np.ndarray:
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
    columns = ["x", "y", "z"] + (["intensity"] if "intensity" in names else [])
    mode = header["DATA"][0].lower()
    body = data[offset:]
    if mode == "ascii":
        rows = body.decode("ascii").split("\n", count)[:count]
        if len(rows) < count:
            raise ValueError(f"POINTS is {count}, the file holds {len(rows)} rows")
        table = np.array([row.split()[: sum(counts)] for row in rows], dtype=np.float64)
        starts = np.cumsum([0] + counts[:-1])
        return table[:, [starts[names.index(c)] for c in columns]]
    if mode != "binary":
        raise ValueError(f"DATA {mode} is not supported (use ascii or binary)")
    kinds = {"F": "f", "I": "i", "U": "u"}
    if any(t not in kinds for t in types):
        raise ValueError(f"unknown TYPE in {types}")
    dtype = np.dtype([(n, f"<{kinds[t]}{s}", (c,)) for n, s, t, c in zip(names, sizes, types, counts)])
    if len(body) < count * dtype.itemsize:
        raise ValueError(f"POINTS is {count} ({count * dtype.itemsize} bytes), the body has {len(body)}")
    table = np.frombuffer(body, dtype=dtype, count=count)
    return np.stack([table[c][:, 0].astype(np.float64) for c in columns], axis=1)


def _check_count(count: int, max_points: int) -> None:
    if count < 0:
        raise ValueError(f"negative point count {count}")
    if count > max_points:
        raise TooLarge(f"{count} points exceed the limit of {max_points} (VXP_MAX_POINTS)")

