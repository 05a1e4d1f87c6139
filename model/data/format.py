"""The on-disk place-dataset format that every converter writes and every trainer reads.

A dataset folder holds `dataset.yaml` (the header) and, per run (traversal), a CSV of samples next to the
image and point-cloud files it names:

    dataset.yaml
    runs/<run>/samples.csv      run,timestamp_us,northing,easting,height,yaw,image,cloud[,condition]
    runs/<run>/images/*.png     RGB images (PNG or JPEG), all of the calibrated image size
    runs/<run>/clouds/*.bin     float32 x, y, z[, intensity] in the LiDAR frame (or .npy, N x 3 / N x 4)

Paths in a CSV are relative to that CSV's folder. A sample is identified by (run, timestamp_us). Positions are
metric (northing/easting in metres, e.g. UTM); yaw is the heading in radians in a convention fixed per dataset
(only differences of yaw are ever used). The reader validates everything up front (files exist, numbers parse,
matrices have the right shape, ids are unique) and raises `DatasetError` naming the file and line of the first
problem; images and clouds themselves are loaded lazily.
"""

from __future__ import annotations

import csv
import io
import math
import os
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from model.errors import DatasetError

FORMAT_VERSION = "vxp-place-dataset/1"
HEADER_NAME = "dataset.yaml"
REQUIRED_COLUMNS = ("run", "timestamp_us", "northing", "easting", "height", "yaw", "image", "cloud")
OPTIONAL_COLUMNS = ("condition",)
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
CLOUD_SUFFIXES = (".bin", ".npy")


@dataclass(frozen=True)
class Calibration:
    """Camera model and LiDAR-to-camera extrinsic.

    Intrinsics are normalised (fx, cx as fractions of the image width; fy, cy of the height) so that the same
    calibration projects onto a feature map of any size (paper, supplementary "Coordinate Frames").
    The camera frame is the usual pinhole one: x right, y down, z forward.
    """

    image_width: int
    image_height: int
    fx: float
    fy: float
    cx: float
    cy: float
    lidar_to_camera: tuple[tuple[float, ...], ...]  # 4 x 4, row-major

    def intrinsics_matrix(self, width: int, height: int) -> np.ndarray:
        """3 x 3 pinhole matrix for an image (or feature map) of the given size in pixels."""
        return np.array(
            [[self.fx * width, 0.0, self.cx * width], [0.0, self.fy * height, self.cy * height], [0.0, 0.0, 1.0]]
        )

    def extrinsic(self) -> np.ndarray:
        return np.array(self.lidar_to_camera, dtype=np.float64)

    def project(self, points: np.ndarray, width: int | None = None,
                height: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """LiDAR-frame points (N x >=3) to pixel coordinates of a width x height image (default: the
        calibrated size). Returns (uv N x 2 float, depth N, inside N bool: positive depth and inside the image)."""
        width = self.image_width if width is None else width
        height = self.image_height if height is None else height
        xyz = np.asarray(points, dtype=np.float64)[:, :3]
        cam = xyz @ self.extrinsic()[:3, :3].T + self.extrinsic()[:3, 3]
        depth = cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uvw = cam @ self.intrinsics_matrix(width, height).T
            uv = uvw[:, :2] / uvw[:, 2:3]
        inside = (depth > 1e-6) & (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (uv[:, 1] < height)
        return uv, depth, inside


@dataclass(frozen=True)
class Thresholds:
    """When two samples show the same place (positive) or surely different places (negative)."""

    positive_m: float
    negative_m: float | None = None  # only needed for training
    yaw_rad: float | None = None  # |yaw difference| must be below this for a positive; None: no yaw limit
    min_time_gap_s: float | None = None  # KITTI revisits: a positive must be this much older than the query


@dataclass(frozen=True)
class Region:
    """An axis-aligned box in (northing, easting); samples inside belong to the test split."""

    name: str
    northing_min: float
    northing_max: float
    easting_min: float
    easting_max: float

    def contains(self, northing: np.ndarray, easting: np.ndarray) -> np.ndarray:
        return (
            (northing >= self.northing_min)
            & (northing <= self.northing_max)
            & (easting >= self.easting_min)
            & (easting <= self.easting_max)
        )


@dataclass(frozen=True)
class Header:
    name: str
    calibration: Calibration
    train: Thresholds
    eval: Thresholds
    test_regions: tuple[Region, ...]
    runs: tuple[str, ...]
    cloud_frame: str = "lidar: x forward, y left, z up, metres"
    description: str = ""
    # (query run, database run) pairs that evaluation averages over; empty: every ordered pair of different runs
    eval_pairs: tuple[tuple[str, str], ...] = ()


@dataclass(frozen=True)
class Sample:
    run: str
    timestamp_us: int
    northing: float
    easting: float
    height: float
    yaw: float
    image: Path  # absolute
    cloud: Path  # absolute
    condition: str = ""

    @property
    def id(self) -> str:
        return f"{self.run}/{self.timestamp_us}"


@dataclass
class PlaceDataset:
    root: Path
    header: Header
    samples: list[Sample]
    _by_run: dict[str, list[int]] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        for i, s in enumerate(self.samples):
            self._by_run.setdefault(s.run, []).append(i)

    def __len__(self) -> int:
        return len(self.samples)

    @property
    def runs(self) -> tuple[str, ...]:
        return self.header.runs

    def run_indices(self, run: str) -> np.ndarray:
        """Indices (into `samples`) of one run, in file order."""
        return np.asarray(self._by_run.get(run, []), dtype=np.int64)

    def positions(self, indices: Sequence[int] | np.ndarray | None = None) -> np.ndarray:
        """N x 2 array of (northing, easting)."""
        chosen = self.samples if indices is None else [self.samples[i] for i in indices]
        return np.array([[s.northing, s.easting] for s in chosen], dtype=np.float64).reshape(-1, 2)

    def yaws(self, indices: Sequence[int] | np.ndarray | None = None) -> np.ndarray:
        chosen = self.samples if indices is None else [self.samples[i] for i in indices]
        return np.array([s.yaw for s in chosen], dtype=np.float64)

    def timestamps_s(self, indices: Sequence[int] | np.ndarray | None = None) -> np.ndarray:
        chosen = self.samples if indices is None else [self.samples[i] for i in indices]
        return np.array([s.timestamp_us * 1e-6 for s in chosen], dtype=np.float64)


# --------------------------------------------------------------------------------------------- lazy loading


def load_image(path: Path) -> np.ndarray:
    """H x W x 3 uint8 RGB."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            return np.asarray(im.convert("RGB"))
    except (OSError, ValueError) as err:
        raise DatasetError(f"{path}: cannot read image: {err}") from None


def load_cloud(path: Path) -> np.ndarray:
    """N x 4 float32 (x, y, z, intensity) in the LiDAR frame; intensity 0 where the file has none."""
    path = Path(path)
    if path.suffix == ".npy":
        try:
            arr = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as err:
            raise DatasetError(f"{path}: cannot read point cloud: {err}") from None
        if arr.ndim != 2 or arr.shape[1] not in (3, 4):
            raise DatasetError(f"{path}: point cloud must be N x 3 or N x 4, got shape {arr.shape}")
        arr = arr.astype(np.float32, copy=False)
    else:
        raw = np.fromfile(path, dtype=np.float32)
        if raw.size % 4:
            raise DatasetError(f"{path}: .bin size {raw.size * 4} bytes is not a multiple of 16 (x, y, z, i float32)")
        arr = raw.reshape(-1, 4)
    if arr.shape[1] == 3:
        arr = np.concatenate([arr, np.zeros((len(arr), 1), np.float32)], axis=1)
    return arr


def save_cloud(path: Path, points: np.ndarray) -> None:
    """Write N x 4 float32 .bin (KITTI layout); N x 3 input gets zero intensity."""
    points = np.asarray(points, dtype=np.float32)
    if points.ndim != 2 or points.shape[1] not in (3, 4):
        raise ValueError(f"points must be N x 3 or N x 4, got {points.shape}")
    if points.shape[1] == 3:
        points = np.concatenate([points, np.zeros((len(points), 1), np.float32)], axis=1)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    np.ascontiguousarray(points).tofile(path)


# --------------------------------------------------------------------------------------------- header parsing


class _YamlDoc:
    """A parsed YAML document that can tell the line of any key path, for error messages."""

    def __init__(self, path: Path):
        self.path = path
        text = path.read_text(encoding="utf-8")
        try:
            self.node = yaml.compose(text, Loader=yaml.SafeLoader)
            self.data = yaml.safe_load(text)
        except yaml.YAMLError as err:
            mark = getattr(err, "problem_mark", None)
            where = f":{mark.line + 1}" if mark is not None else ""
            raise DatasetError(f"{path}{where}: invalid YAML: {getattr(err, 'problem', err)}") from None
        if not isinstance(self.data, dict):
            raise DatasetError(f"{path}:1: the header must be a YAML mapping")

    def line(self, keys: Sequence[str | int]) -> int:
        node, line = self.node, 1
        for key in keys:
            if isinstance(node, yaml.MappingNode):
                found = next((v for k, v in node.value if k.value == key), None)
            elif isinstance(node, yaml.SequenceNode) and isinstance(key, int) and key < len(node.value):
                found = node.value[key]
            else:
                found = None
            if found is None:
                break
            node, line = found, found.start_mark.line + 1
        return line

    def fail(self, keys: Sequence[str | int], message: str) -> DatasetError:
        dotted = ".".join(str(k) for k in keys)
        return DatasetError(f"{self.path}:{self.line(keys)}: {dotted}: {message}")

    def get(self, keys: Sequence[str | int], required: bool = True) -> Any:
        value: Any = self.data
        for i, key in enumerate(keys):
            ok = (isinstance(value, dict) and key in value) or (
                isinstance(value, list) and isinstance(key, int) and key < len(value)
            )
            if not ok:
                if required:
                    raise self.fail(keys[: i + 1], "missing")
                return None
            value = value[key]
        return value

    def number(self, keys: Sequence[str | int], required: bool = True, positive: bool = False) -> float | None:
        value = self.get(keys, required)
        if value is None and not required:
            return None
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise self.fail(keys, f"expected a finite number, got {value!r}")
        if positive and value <= 0:
            raise self.fail(keys, f"must be positive, got {value!r}")
        return float(value)

    def text(self, keys: Sequence[str | int], required: bool = True) -> str:
        value = self.get(keys, required)
        if value is None:
            return ""
        if not isinstance(value, str) or not value.strip():
            raise self.fail(keys, f"expected a non-empty string, got {value!r}")
        return value


def _thresholds(doc: _YamlDoc, key: str) -> Thresholds:
    return Thresholds(
        positive_m=doc.number([key, "positive_m"], positive=True),
        negative_m=doc.number([key, "negative_m"], required=False, positive=True),
        yaw_rad=doc.number([key, "yaw_rad"], required=False, positive=True),
        min_time_gap_s=doc.number([key, "min_time_gap_s"], required=False),
    )


def _parse_header(path: Path) -> Header:
    doc = _YamlDoc(path)
    version = doc.get(["format"])
    if version != FORMAT_VERSION:
        raise doc.fail(["format"], f"expected {FORMAT_VERSION!r}, got {version!r}")

    size = doc.get(["calibration", "image_size"])
    if not (isinstance(size, list) and len(size) == 2 and all(isinstance(v, int) and v > 0 for v in size)):
        raise doc.fail(["calibration", "image_size"], f"expected [width, height] in pixels, got {size!r}")
    matrix = doc.get(["calibration", "lidar_to_camera"])
    rows = matrix if isinstance(matrix, list) else []
    if len(rows) != 4 or any(not isinstance(r, list) or len(r) != 4 for r in rows):
        shape = f"{len(rows)} x {[len(r) if isinstance(r, list) else '?' for r in rows]}"
        raise doc.fail(["calibration", "lidar_to_camera"], f"expected a 4 x 4 matrix, got {shape}")
    for i in range(4):
        for j in range(4):
            doc.number(["calibration", "lidar_to_camera", i, j])
    ext = np.array(rows, dtype=np.float64)
    if not np.allclose(ext[3], [0, 0, 0, 1]) or abs(np.linalg.det(ext[:3, :3]) - 1.0) > 1e-3:
        raise doc.fail(["calibration", "lidar_to_camera"], "not a rigid transform (last row 0 0 0 1, rotation det 1)")
    calibration = Calibration(
        image_width=size[0],
        image_height=size[1],
        fx=doc.number(["calibration", "fx"], positive=True),
        fy=doc.number(["calibration", "fy"], positive=True),
        cx=doc.number(["calibration", "cx"]),
        cy=doc.number(["calibration", "cy"]),
        lidar_to_camera=tuple(tuple(float(v) for v in r) for r in rows),
    )

    regions_raw = doc.get(["test_regions"])
    if not isinstance(regions_raw, list):
        raise doc.fail(["test_regions"], "expected a list of boxes")
    regions = []
    for i, _ in enumerate(regions_raw):
        bounds = [doc.number(["test_regions", i, k])
                  for k in ("northing_min", "northing_max", "easting_min", "easting_max")]
        if bounds[0] >= bounds[1] or bounds[2] >= bounds[3]:
            raise doc.fail(["test_regions", i], "each _min must be below its _max")
        regions.append(Region(str(doc.get(["test_regions", i, "name"], required=False) or f"region_{i}"), *bounds))

    runs = doc.get(["runs"])
    if not isinstance(runs, list) or not runs or not all(isinstance(r, str) and r for r in runs):
        raise doc.fail(["runs"], f"expected a non-empty list of run names, got {runs!r}")
    if len(set(runs)) != len(runs):
        dup = next(r for r in runs if runs.count(r) > 1)
        raise doc.fail(["runs"], f"duplicate run {dup!r}")

    pairs = doc.get(["eval_pairs"], required=False) or []
    if not isinstance(pairs, list):
        raise doc.fail(["eval_pairs"], "expected a list of [query_run, database_run] pairs")
    for i, pair in enumerate(pairs):
        if not (isinstance(pair, list) and len(pair) == 2 and all(p in runs for p in pair) and pair[0] != pair[1]):
            raise doc.fail(["eval_pairs", i],
                           f"expected [query_run, database_run] of two different listed runs, got {pair!r}")

    return Header(
        name=doc.text(["name"]),
        calibration=calibration,
        train=_thresholds(doc, "train"),
        eval=_thresholds(doc, "eval"),
        test_regions=tuple(regions),
        runs=tuple(runs),
        cloud_frame=doc.text(["cloud_frame"], required=False) or Header.cloud_frame,
        description=str(doc.get(["description"], required=False) or ""),
        eval_pairs=tuple((str(q), str(d)) for q, d in pairs),
    )


# --------------------------------------------------------------------------------------------- samples parsing


def _parse_float(where: str, column: str, text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise DatasetError(f"{where}: column {column!r}: {text!r} is not a number") from None
    if not math.isfinite(value):
        raise DatasetError(f"{where}: column {column!r}: {text!r} is not finite")
    return value


def _parse_samples(csv_path: Path, run: str, check_files: bool) -> list[Sample]:
    if not csv_path.is_file():
        raise DatasetError(f"{csv_path}: samples file of run {run!r} is missing")
    with csv_path.open(newline="", encoding="utf-8") as fh:
        reader = csv.reader(fh)
        columns = next(reader, None)
        if columns is None:
            raise DatasetError(f"{csv_path}:1: empty file, expected a header row")
        missing = [c for c in REQUIRED_COLUMNS if c not in columns]
        if missing:
            raise DatasetError(f"{csv_path}:1: missing column(s) {', '.join(missing)}")
        unknown = [c for c in columns if c not in REQUIRED_COLUMNS + OPTIONAL_COLUMNS]
        if unknown:
            raise DatasetError(f"{csv_path}:1: unknown column(s) {', '.join(unknown)}")
        col = {c: columns.index(c) for c in columns}
        samples: list[Sample] = []
        seen: dict[int, int] = {}
        for row in reader:
            where = f"{csv_path}:{reader.line_num}"
            if not row:
                continue
            if len(row) != len(columns):
                raise DatasetError(f"{where}: expected {len(columns)} fields, got {len(row)}")
            if row[col["run"]] != run:
                raise DatasetError(f"{where}: run {row[col['run']]!r} does not match its folder's run {run!r}")
            try:
                timestamp = int(row[col["timestamp_us"]])
            except ValueError:
                raise DatasetError(
                    f"{where}: column 'timestamp_us': {row[col['timestamp_us']]!r} is not an integer"
                ) from None
            if timestamp in seen:
                raise DatasetError(
                    f"{where}: duplicate sample id {run}/{timestamp} (first on line {seen[timestamp]})"
                )
            seen[timestamp] = reader.line_num
            values = {c: _parse_float(where, c, row[col[c]]) for c in ("northing", "easting", "height", "yaw")}
            files = {}
            for c, suffixes in (("image", IMAGE_SUFFIXES), ("cloud", CLOUD_SUFFIXES)):
                rel = row[col[c]]
                target = (csv_path.parent / rel).resolve()
                if Path(rel).suffix.lower() not in suffixes:
                    raise DatasetError(f"{where}: column {c!r}: {rel!r} must end in one of {', '.join(suffixes)}")
                if check_files and not target.is_file():
                    raise DatasetError(f"{where}: column {c!r}: file {rel!r} does not exist")
                files[c] = target
            condition = row[col["condition"]] if "condition" in col else ""
            samples.append(Sample(run, timestamp, **values, **files, condition=condition))
    if not samples:
        raise DatasetError(f"{csv_path}: run {run!r} has no samples")
    return samples


def run_csv_path(root: Path, run: str) -> Path:
    return Path(root) / "runs" / run / "samples.csv"


def read_dataset(root: Path | str, check_files: bool = True) -> PlaceDataset:
    """Read and validate a place-dataset folder; raises DatasetError naming the first problem."""
    root = Path(root)
    header_path = root / HEADER_NAME
    if not header_path.is_file():
        raise DatasetError(f"{header_path}: missing; is {root} a place-dataset folder?")
    header = _parse_header(header_path)
    samples: list[Sample] = []
    for run in header.runs:
        samples.extend(_parse_samples(run_csv_path(root, run), run, check_files))
    return PlaceDataset(root=root, header=header, samples=samples)


# --------------------------------------------------------------------------------------------- writing


def _header_dict(header: Header) -> dict[str, Any]:
    c = header.calibration

    def thresholds(t: Thresholds) -> dict[str, float]:
        return {k: v for k, v in asdict(t).items() if v is not None}

    return {
        "format": FORMAT_VERSION,
        "name": header.name,
        "description": header.description,
        "cloud_frame": header.cloud_frame,
        "calibration": {
            "image_size": [c.image_width, c.image_height],
            "fx": c.fx,
            "fy": c.fy,
            "cx": c.cx,
            "cy": c.cy,
            "lidar_to_camera": [list(r) for r in c.lidar_to_camera],
        },
        "train": thresholds(header.train),
        "eval": thresholds(header.eval),
        "test_regions": [asdict(r) for r in header.test_regions],
        "runs": list(header.runs),
        **({"eval_pairs": [list(p) for p in header.eval_pairs]} if header.eval_pairs else {}),
    }


def write_header(root: Path | str, header: Header) -> None:
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    text = yaml.safe_dump(_header_dict(header), sort_keys=False, default_flow_style=None, width=120)
    (root / HEADER_NAME).write_text(text, encoding="utf-8")


def write_samples(root: Path | str, run: str, samples: Iterable[Sample]) -> Path:
    """Write one run's samples.csv; image/cloud paths are stored relative to the CSV's folder (with `..` where the
    files live elsewhere, as a validation dataset's do: model/data/validation.py)."""
    csv_path = run_csv_path(Path(root), run)
    csv_path.parent.mkdir(parents=True, exist_ok=True)
    base = csv_path.parent.resolve()
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(REQUIRED_COLUMNS + OPTIONAL_COLUMNS)
    for s in samples:
        if s.run != run:
            raise ValueError(f"sample {s.id} does not belong to run {run!r}")
        writer.writerow(
            [
                s.run,
                s.timestamp_us,
                repr(float(s.northing)),
                repr(float(s.easting)),
                repr(float(s.height)),
                repr(float(s.yaw)),
                Path(os.path.relpath(Path(s.image).resolve(), base)).as_posix(),
                Path(os.path.relpath(Path(s.cloud).resolve(), base)).as_posix(),
                s.condition,
            ]
        )
    csv_path.write_text(buf.getvalue(), encoding="utf-8")
    return csv_path


def write_dataset(root: Path | str, header: Header, samples: Iterable[Sample]) -> None:
    """Write the header and every run's CSV (the image and cloud files must already be in place)."""
    by_run: dict[str, list[Sample]] = {r: [] for r in header.runs}
    for s in samples:
        if s.run not in by_run:
            raise ValueError(f"sample {s.id}: run {s.run!r} is not in the header's runs")
        by_run[s.run].append(s)
    write_header(root, header)
    for run, run_samples in by_run.items():
        write_samples(root, run, run_samples)
