"""Service settings, read from `VXP_*` environment variables in one place (`vxp serve` options override some)."""

from __future__ import annotations

import os
from dataclasses import MISSING, dataclass, fields
from pathlib import Path

from common.host import CORES
from service.errors import ConfigError

ENV_PREFIX = "VXP_"
ADMIN_TOKEN_ENV = "VXP_ADMIN_TOKEN"

MIB = 1 << 20
MAY_BE_ZERO = {"VXP_BATCH_WINDOW_MS", "VXP_DECODE_WORKERS", "VXP_DECODE_WAIT_SECONDS"}


@dataclass(frozen=True)
class Settings:
    """Everything the service can be configured with; each field is the environment variable VXP_<FIELD>."""

    artifacts: Path
    store: Path
    admin_token: str | None = None  # no token: every write is refused (with a message saying how to set one)
    read_token: str | None = None  # set: queries, encodes and reads need it (or the admin token)
    max_body_bytes: int = 64 * MIB  # one uploaded file (413 above)
    max_archive_bytes: int = 2048 * MIB  # one bulk archive upload (413 above)
    max_points: int = 2_000_000  # points per cloud
    max_image_pixels: int = 50_000_000  # width x height of an uploaded image, checked before decoding
    max_archive_members: int = 100_000
    max_unpacked_bytes: int = 8192 * MIB  # sum of an archive's member sizes (archive bombs)
    max_tile_bytes: int = 2048 * MIB  # one georeferenced tile in an archive
    max_georeferenced_points: int = 100_000_000  # points of all tiles of one georeferenced job (32 bytes each)
    # More intra-op threads than cores makes a lone query's parallel regions wait for descheduled threads
    # (benchmarks/service-load.md).
    threads: int = CORES  # intra-op threads of onnxruntime, torch and FAISS (default: the cores this process may use)
    # Micro-batching is off by default: with the CPU model on 2 cores it lost throughput (benchmarks/service-load.md).
    image_batch: int = 1  # concurrent image encodes run together in one ONNX call, at most this many (1: one each)
    search_batch: int = 1  # concurrent searches of one map run together in one FAISS call, at most this many
    batch_window_ms: float = 0.0  # how long a batch waits for more (0: only requests already waiting join it)
    onnx_spinning: bool = False  # idle ONNX intra-op threads spin (onnxruntime's default); off, they sleep
    # fp32 (image_encoder.onnx), a variant the artifact folder ships (int8-dynamic, int8-static), or auto: the
    # shipped variant that `vxp export` measured fastest, else fp32 (docs/artifacts.md)
    image_encoder: str = "auto"
    jpeg_draft: bool = True  # JPEG decoded at the smallest DCT scale that still fills the encoder's input; false: whole
    index_save_seconds: float = 2.0  # how often changed FAISS indexes are written back (they are derived data)
    seed_archive: Path | None = None  # a bulk archive (places.csv + files) to fill `seed_map` on first start
    seed_map: str = "demo"
    seed_modality: str = "cloud"
    # Hostile requests at the edge (issue 34)
    max_header_bytes: int = 64 * 1024  # request line and headers of one request (`vxp serve`: 431 or 400 above)
    # Decode isolation and memory budget (service/decoding.py, service/admission.py)
    decode_workers: int = CORES  # processes that decode uploads (0: in the request's thread, no deadline or cap)
    decode_seconds: float = 20.0  # a decode running longer is killed with its worker (422)
    decode_memory_bytes: int = 1024 * MIB  # memory one decode may take in its worker (413 above)
    decode_budget_bytes: int = 2048 * MIB  # estimated memory of all decodes at once (more wait, then 503)
    decode_wait_seconds: float = 5.0  # how long a decode waits for room in the budget before its 503
    # Jobs (issue 34): a job whose last N starts each ended with the process (killed, crashed) before it made
    # progress is ended 'failed' at its next start instead of bringing the service down again.
    job_max_stalled_starts: int = 3

    @classmethod
    def from_env(cls, environ: dict[str, str] | None = None) -> Settings:
        environ = dict(os.environ if environ is None else environ)
        values: dict[str, object] = {}
        for field in fields(cls):
            name = ENV_PREFIX + field.name.upper()
            raw = environ.get(name)
            if raw is None or raw == "":
                if field.name in ("artifacts", "store"):
                    raise ConfigError(f"{name} is not set: give the {field.name} folder (vxp serve --{field.name} DIR)")
                continue
            values[field.name] = _parse(name, raw, field.default)
        for name in ("artifacts", "store", "seed_archive"):
            if name in values:
                values[name] = Path(str(values[name]))
        return cls(**values)  # type: ignore[arg-type]


def _parse(name: str, raw: str, default: object) -> object:
    """Convert one environment value to the type of its default; a bad number is a configuration error."""
    if default is MISSING or default is None or isinstance(default, str | Path):
        return raw
    if isinstance(default, bool):
        if raw.lower() not in ("true", "false", "1", "0"):
            raise ConfigError(f"{name}={raw!r} is not a boolean (true or false)")
        return raw.lower() in ("true", "1")
    try:
        value = type(default)(raw)
    except ValueError:
        raise ConfigError(f"{name}={raw!r} is not a {type(default).__name__}") from None
    if value < 0 or (value == 0 and name not in MAY_BE_ZERO):
        raise ConfigError(f"{name}={raw!r} must be {'non-negative' if name in MAY_BE_ZERO else 'positive'}")
    return value
