"""The artifact manifest (manifest.json, docs/artifacts.md): the one contract between `vxp export`, which writes it,
and the service and `vxp eval ARTIFACTS`, which read it. Its fields, its format version, its writer and its reader.

Versions: 1 (until issue 22) is VXP's alone and has no `method`, `normalized` or `range_image`; 2 names its method;
3 (issue 23) may ship faster variants of the image encoder (`image_encoder.variants`, `variant_checks`). All three
read; `write_manifest` writes 3.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from common.fsio import write_atomic

FORMAT = "vxp-artifacts/3"
METHODS = ("vxp", "cattaneo", "liploc")  # VXP and the paper's baselines
FORMATS = {"vxp-artifacts/1": ("vxp",), "vxp-artifacts/2": METHODS, FORMAT: METHODS}  # format -> its methods
MANIFEST_FILE = "manifest.json"
METRIC = "l2"  # the retrieval distance: Euclidean for every method, normalised descriptors or not


class ManifestError(ValueError):
    """A manifest.json that is not one of FORMATS; the message names the file and the field."""


@dataclass(frozen=True)
class ImageVariant:
    """A faster form of the image encoder that `vxp export` measured and shipped (export/variants.py)."""

    file: str
    sha256: str
    speedup: float  # x fp32, on the exporting machine
    figures: dict[str, Any] = field(default_factory=dict)  # the rest of its measurement, as variant_checks has it

    def to_json(self) -> dict[str, Any]:
        return {"file": self.file, "sha256": self.sha256, "speedup": self.speedup, **self.figures}

    @classmethod
    def from_json(cls, raw: object, where: str) -> ImageVariant:
        raw = _object(raw, where)
        figures = {k: v for k, v in raw.items() if k not in ("file", "sha256", "speedup")}
        return cls(_text(raw, "file", where), _text(raw, "sha256", where), _number(raw, "speedup", where), figures)


@dataclass(frozen=True)
class ImageEncoder:
    """image_encoder.onnx: uint8 RGB [N, height, width, 3] named `input` -> float32 [N, D] named `output`."""

    file: str
    input: str
    output: str
    width: int
    height: int
    variants: dict[str, ImageVariant] = field(default_factory=dict)  # name -> variant (format 3; none before)

    def to_json(self) -> dict[str, Any]:
        return {"file": self.file, "input": self.input, "output": self.output, "width": self.width,
                "height": self.height, "variants": {name: v.to_json() for name, v in self.variants.items()}}

    @classmethod
    def from_json(cls, raw: object, where: str) -> ImageEncoder:
        raw = _object(raw, where)
        variants = _object(raw.get("variants", {}), f"{where}.variants")
        return cls(_text(raw, "file", where), _text(raw, "input", where), _text(raw, "output", where),
                   _integer(raw, "width", where), _integer(raw, "height", where),
                   {name: ImageVariant.from_json(v, f"{where}.variants.{name}") for name, v in variants.items()})


@dataclass(frozen=True)
class CloudEncoder:
    """cloud_encoder.pt: float32 [N, 3|4] points in the LiDAR frame -> float32 [D]."""

    file: str
    point_cloud_range: tuple[float, float, float, float, float, float]  # x, y, z min then max (m): no point outside
    # it reaches the network
    preprocessing: dict[str, Any] = field(default_factory=dict)  # what the method's preprocessing baked into the
    # module: the voxel grid (and `projection`, VXP's) or `range_image` (LIP-Loc's)

    def to_json(self) -> dict[str, Any]:
        return {"file": self.file, "point_cloud_range": list(self.point_cloud_range), **self.preprocessing}

    @classmethod
    def from_json(cls, raw: object, where: str) -> CloudEncoder:
        raw = _object(raw, where)
        box = _field(raw, "point_cloud_range", where, list, "a list of 6 numbers")
        if len(box) != 6 or not all(_is_number(v) for v in box):
            raise ManifestError(f"{where}.point_cloud_range is {box!r}, expected a list of 6 numbers")
        preprocessing = {k: v for k, v in raw.items() if k not in ("file", "point_cloud_range")}
        return cls(_text(raw, "file", where), tuple(float(v) for v in box), preprocessing)  # type: ignore[arg-type]


@dataclass(frozen=True)
class Camera:
    """The calibrated camera training used: its image size, normalised intrinsics and LiDAR-to-camera extrinsic."""

    image_width: int
    image_height: int
    fx: float
    fy: float
    cx: float
    cy: float
    lidar_to_camera: tuple[tuple[float, ...], ...]  # 4 x 4, row-major

    def to_json(self) -> dict[str, Any]:
        return {"image_width": self.image_width, "image_height": self.image_height, "fx": self.fx, "fy": self.fy,
                "cx": self.cx, "cy": self.cy, "lidar_to_camera": [list(row) for row in self.lidar_to_camera]}

    @classmethod
    def from_json(cls, raw: object, where: str) -> Camera:
        raw = _object(raw, where)
        matrix = _field(raw, "lidar_to_camera", where, list, "a 4 x 4 list of numbers")
        if len(matrix) != 4 or not all(isinstance(r, list) and len(r) == 4 and all(map(_is_number, r)) for r in matrix):
            raise ManifestError(f"{where}.lidar_to_camera is {matrix!r}, expected a 4 x 4 list of numbers")
        return cls(_integer(raw, "image_width", where), _integer(raw, "image_height", where),
                   *(_number(raw, name, where) for name in ("fx", "fy", "cx", "cy")),
                   tuple(tuple(float(v) for v in row) for row in matrix))


@dataclass(frozen=True)
class Manifest:
    method: str  # vxp, or a baseline: cattaneo | liploc
    descriptor_dim: int
    normalized: bool  # L2-normalised descriptors (LIP-Loc's); the distance is `metric` either way
    image_encoder: ImageEncoder
    cloud_encoder: CloudEncoder
    camera: Camera
    model_hash: str  # sha256 of image_encoder.onnx's bytes followed by cloud_encoder.pt's
    source: dict[str, Any] = field(default_factory=dict)  # the run, its config's and checkpoints' sha256
    parity: dict[str, Any] = field(default_factory=dict)  # the export's parity figures
    variant_checks: dict[str, Any] | None = None  # the variants' bar and every candidate's figures (format 3)
    metric: str = METRIC
    format: str = FORMAT

    def to_json(self) -> dict[str, Any]:
        raw: dict[str, Any] = {
            "format": self.format, "method": self.method, "descriptor_dim": self.descriptor_dim, "metric": self.metric,
            "normalized": self.normalized, "image_encoder": self.image_encoder.to_json(),
            "cloud_encoder": self.cloud_encoder.to_json(), "camera": self.camera.to_json(),
            "model_hash": self.model_hash, "source": self.source, "parity": self.parity,
        }
        if self.variant_checks is not None:
            raw["variant_checks"] = self.variant_checks
        return raw

    @classmethod
    def from_json(cls, raw: object) -> Manifest:
        """The manifest of a JSON object of any of FORMATS; ManifestError names the first field that is wrong."""
        raw = _object(raw, "the manifest")
        version = raw.get("format")
        methods = FORMATS.get(version)  # type: ignore[arg-type]
        if methods is None:
            raise ManifestError(f"format is {version!r}, expected one of {', '.join(FORMATS)}")
        method = raw.get("method", "vxp") if version == "vxp-artifacts/1" else _text(raw, "method", "")
        if method not in methods:
            raise ManifestError(f"method {method!r} is not one of {', '.join(methods)} ({version})")
        metric = _text(raw, "metric", "")
        if metric != METRIC:
            raise ManifestError(f"metric {metric!r} is not supported (only {METRIC!r})")
        checks = raw.get("variant_checks")
        return cls(
            method=method,
            descriptor_dim=_integer(raw, "descriptor_dim", ""),
            normalized=_field(raw, "normalized", "", bool, "true or false", default=False),
            image_encoder=ImageEncoder.from_json(_field(raw, "image_encoder", "", dict, "an object"), "image_encoder"),
            cloud_encoder=CloudEncoder.from_json(_field(raw, "cloud_encoder", "", dict, "an object"), "cloud_encoder"),
            camera=Camera.from_json(_field(raw, "camera", "", dict, "an object"), "camera"),
            model_hash=_text(raw, "model_hash", "").removeprefix("sha256:"),
            source=_field(raw, "source", "", dict, "an object", default={}),
            parity=_field(raw, "parity", "", dict, "an object", default={}),
            variant_checks=None if checks is None else _object(checks, "variant_checks"),
            metric=metric,
            format=version,  # type: ignore[arg-type]
        )


def write_manifest(folder: Path, manifest: Manifest) -> dict[str, Any]:
    """Write folder/manifest.json; returns the JSON object written. What the reader would refuse is never written."""
    raw = manifest.to_json()
    Manifest.from_json(raw)
    write_atomic(Path(folder) / MANIFEST_FILE, (json.dumps(raw, indent=2) + "\n").encode("utf-8"))
    return raw


def read_manifest(folder: Path) -> Manifest:
    """folder/manifest.json, checked. ManifestError names the file and the field that is wrong; a missing file
    raises FileNotFoundError (and any other OSError as it comes)."""
    path = Path(folder) / MANIFEST_FILE
    text = path.read_bytes()
    try:
        return Manifest.from_json(json.loads(text))
    except ValueError as err:  # a ManifestError, or not JSON, or not UTF-8
        raise ManifestError(f"{path} is not a valid artifact manifest: {err}") from None


_MISSING = object()


def _field(raw: dict[str, Any], key: str, where: str, kind: type, expected: str, default: Any = _MISSING) -> Any:
    name = f"{where}.{key}" if where else key
    if key not in raw:
        if default is _MISSING:
            raise ManifestError(f"{name} is missing")
        return default
    value = raw[key]
    if not isinstance(value, kind) or (kind is not bool and isinstance(value, bool)):
        raise ManifestError(f"{name} is {value!r}, expected {expected}")
    return value


def _object(value: object, where: str) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise ManifestError(f"{where} is {value!r}, expected an object")
    return value


def _text(raw: dict[str, Any], key: str, where: str) -> str:
    return _field(raw, key, where, str, "a string")


def _integer(raw: dict[str, Any], key: str, where: str) -> int:
    return _field(raw, key, where, int, "an integer")


def _number(raw: dict[str, Any], key: str, where: str) -> float:
    return float(_field(raw, key, where, (int, float), "a number"))  # type: ignore[arg-type]


def _is_number(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)
