"""Request and response bodies of the HTTP API (they make up the OpenAPI spec, with examples)."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field
from pydantic.json_schema import SkipJsonSchema

from service.formats import LAYOUTS
from service.index import MapIndex
from service.retrieval import MAX_K, Hit
from service.store import MAX_COORDINATE_M, JobRecord, MapRecord, PlaceRecord

# Numbers that must be numbers: true/false are refused (pydantic's lax mode would read them as 1 and 0).
StrictFinite = Annotated[float, Field(strict=True, allow_inf_nan=False)]
# A northing, easting or height in metres, |value| <= MAX_COORDINATE_M; a radius up to the widest distance of two.
Coordinate = Annotated[float, Field(ge=-MAX_COORDINATE_M, le=MAX_COORDINATE_M, allow_inf_nan=False)]
Radius = Annotated[float, Field(gt=0, le=2 * MAX_COORDINATE_M, allow_inf_nan=False, description="Metres.")]
NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$"
MapName = Annotated[str, Field(pattern=NAME_PATTERN, examples=["town-day"])]
Modality = Literal["image", "cloud"]
IndexKind = Literal["exact", "hnsw", "ivf"]
PointLayout = Literal[LAYOUTS]  # type: ignore[valid-type]
LAYOUT_DOC = ("How headerless point files (.bin) are read: xyzi (KITTI: 4 float32 a point), xyzir (nuScenes: 5),"
              " xyz (3), or auto: only when the file's length or columns single one layout out, else 422.")
NUSCENES_LIDAR = [[0.0, 1.0, 0.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
SHA256 = "3f2a9c1e5b7d4f608a1b2c3d4e5f60718293a4b5c6d7e8f90a1b2c3d4e5f6071"


class ErrorBody(BaseModel):
    error: str = Field(description="What was wrong, in one sentence.", examples=["map 'town' does not exist"])
    detail: list[dict[str, object]] | None = Field(
        None, description="Per-field problems of a request that failed validation.")


# None is only the Python default of a field that is left out (of a form, or an answer), never sent as null: the spec
# gives the field's type alone, not "or null".
Absent = SkipJsonSchema[None]


class Health(BaseModel):
    status: Literal["ok"] = "ok"


class Ready(BaseModel):
    """Whether the service is ready: all of it to a client that may read (every client without VXP_READ_TOKEN),
    `ready` alone to others (probes)."""

    ready: bool
    model_hash: str | Absent = Field(None, examples=[SHA256])
    method: str | Absent = Field(None, description="The method of the loaded encoders: vxp, or a baseline"
                                 " (cattaneo, liploc).", examples=["vxp"])
    descriptor_dim: int | Absent = Field(None, examples=[256])
    image_encoder: str | Absent = Field(None, description="The image encoder loaded: fp32, or a faster variant"
                                        " the artifact folder ships (VXP_IMAGE_ENCODER).",
                                        examples=["fp32", "int8-dynamic"])
    maps: int | Absent = Field(None, description="Maps whose index is loaded.", examples=[2])




class Camera(BaseModel):
    """A pinhole camera's intrinsics in pixels (OpenCV's convention: pixel centres at integer coordinates)."""

    model_config = ConfigDict(extra="forbid")

    width: Annotated[int, Field(ge=1, le=100_000, examples=[1600])]
    height: Annotated[int, Field(ge=1, le=100_000, examples=[900])]
    fx: Annotated[StrictFinite, Field(gt=0, examples=[1266.4])]
    fy: Annotated[StrictFinite, Field(gt=0, examples=[1266.4])]
    cx: Annotated[StrictFinite, Field(examples=[816.3])]
    cy: Annotated[StrictFinite, Field(examples=[491.5])]


class VirtualLidar(BaseModel):
    """The scan pattern of the LiDAR the model was trained with: evenly spaced beams over a vertical field of view."""

    model_config = ConfigDict(extra="forbid")

    beams: Annotated[int, Field(ge=1, le=512, examples=[32])]
    top_deg: Annotated[StrictFinite, Field(ge=-90, le=90, examples=[10.67])]
    bottom_deg: Annotated[StrictFinite, Field(ge=-90, le=90, examples=[-30.67])]
    azimuth_steps: Annotated[int, Field(ge=8, le=20_000, examples=[1024])]


class SensorProfile(BaseModel):
    """The sensor setup of a rig other than the training one (service/profiles.py); parts left out are the
    identity. Validated on arrival (a rigid transform, finite values) and applied before encoding."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{"lidar_to_encoder": NUSCENES_LIDAR}]})

    lidar_to_encoder: Annotated[
        list[Annotated[list[StrictFinite], Field(min_length=4, max_length=4)]] | None,
        Field(min_length=4, max_length=4, description="4 x 4 rigid transform, row-major, from this LiDAR's frame"
              " into the encoder's (x forward, y left, z up), applied to every point.")] = None
    camera: Camera | None = Field(None, description="The query camera's intrinsics: images are resampled into the"
                                  " training camera's view. Absent: a centre crop to the training aspect ratio.")
    virtual_lidar: VirtualLidar | None = Field(None, description="Georeferenced clouds (tile cuts, queries given"
                                               " their origin) keep what this LiDAR at the pose would see: the"
                                               " nearest point per beam and azimuth step. Absent: every point.")


class MapCreate(BaseModel):
    model_config = ConfigDict(extra="forbid", json_schema_extra={
        "examples": [{"name": "town-day", "modality": "cloud", "index_kind": "exact"},
                     {"name": "boston-seaport", "modality": "cloud", "point_layout": "xyzir",
                      "profile": {"lidar_to_encoder": NUSCENES_LIDAR}}]})

    name: MapName
    modality: Modality = Field(description="What the map's places are: camera images or LiDAR clouds.")
    index_kind: IndexKind = Field("exact", description="exact L2 (default), or HNSW / IVF for large maps.")
    point_layout: PointLayout = Field("auto", description=LAYOUT_DOC + " A request may state its own.")
    profile: SensorProfile = Field(default_factory=SensorProfile, description="The rig the map's places come from;"
                                   " also the default of queries to this map.")


class Integrity(BaseModel):
    """What the checksums found wrong with the map's stored data (service/store.py check_rows, service/index.py
    check_index_file)."""

    damaged_places: list[int] = Field(description="Places whose stored descriptor is damaged (fails its checksum or"
                                      " is not finite): left out of the index and of every answer until their file"
                                      " is uploaded again (which repairs the row) or they are deleted.",
                                      examples=[[]])
    repairs: list[str] = Field(description="What was found wrong and repaired since the service started: an index"
                               " file rebuilt from the record, a damaged row restored from the index file's copy"
                               " of its descriptor (the copy matches the row's checksum).", examples=[[]])


class MapOut(BaseModel):
    name: str = Field(examples=["town-day"])
    modality: Modality
    index_kind: IndexKind
    model_hash: str = Field(description="The encoders that filled the map.", examples=[SHA256])
    descriptor_dim: int = Field(examples=[256])
    point_layout: PointLayout
    profile: SensorProfile
    size: int = Field(description="Places in the record.", examples=[1200])
    index_size: int = Field(description="Places in the loaded index (once loaded: size less the damaged places).",
                            examples=[1200])
    comparable: bool = Field(description="False when the map was filled by a model other than the loaded one.")
    created_at: float = Field(description="Unix time.", examples=[1767225600.0])
    integrity: Integrity

    @classmethod
    def of(cls, record: MapRecord, index: MapIndex, model_hash: str) -> MapOut:
        return cls(name=record.name, modality=record.modality, index_kind=record.index_kind,  # type: ignore[arg-type]
                   point_layout=record.point_layout, profile=SensorProfile(**record.profile),
                   model_hash=record.model_hash, descriptor_dim=record.descriptor_dim, size=record.size,
                   index_size=index.size, comparable=record.model_hash == model_hash, created_at=record.created_at,
                   integrity=Integrity(damaged_places=list(index.damaged), repairs=list(index.repairs)))


class MapList(BaseModel):
    maps: list[MapOut]


class PlaceOut(BaseModel):
    id: int = Field(examples=[17])
    map: str = Field(examples=["town-day"])
    northing: float = Field(description="Metres.", examples=[5735123.4])
    easting: float = Field(description="Metres.", examples=[620412.9])
    height: float | None = Field(None, examples=[64.2])
    yaw: float | None = Field(None, description="Heading in radians.", examples=[1.57])
    timestamp: float | None = Field(None, description="Seconds (Unix time or the run's clock).",
                                    examples=[1547206396.5])
    tags: dict[str, str] = Field(default_factory=dict, examples=[{"run": "2019-01-11", "weather": "sun"}])
    content_hash: str = Field(description="sha256 of the file and pose; the same file at the same pose is one place.")
    created_at: float

    @classmethod
    def of(cls, place: PlaceRecord, map_name: str) -> PlaceOut:
        pose = place.pose
        return cls(id=place.id, map=map_name, northing=pose.northing, easting=pose.easting, height=pose.height,
                   yaw=pose.yaw, timestamp=pose.timestamp, tags=place.tags, content_hash=place.content_hash,
                   created_at=place.created_at)


class PlaceList(BaseModel):
    places: list[PlaceOut]
    total: int
    offset: int
    limit: int


class EncodeOut(BaseModel):
    modality: Modality
    format: str = Field(description="Detected from the bytes.", examples=["las"])
    point_layout: PointLayout | None = Field(None, description="The layout a headerless point file was read with.")
    dim: int = Field(examples=[256])
    descriptor: list[float]
    model_hash: str = Field(examples=[SHA256])


class PriorIn(BaseModel):
    model_config = ConfigDict(extra="forbid")

    northing: Coordinate
    easting: Coordinate
    radius: Radius


class DescriptorQuery(BaseModel):
    model_config = ConfigDict(extra="forbid", json_schema_extra={
        "examples": [{"descriptor": [0.1] * 4, "k": 5, "prior": {"northing": 10.0, "easting": 20.0, "radius": 50.0}}]})

    descriptor: list[StrictFinite] = Field(description="A descriptor of this model's length (descriptor_dim).")
    k: Annotated[int, Field(ge=1, le=MAX_K)] = 5
    prior: PriorIn | None = None
    model_hash: str | None = Field(None, description="If given, must be the loaded model's hash.")


class HitOut(BaseModel):
    rank: int = Field(examples=[1])
    distance: float = Field(description="Euclidean distance between descriptors.", examples=[0.83])
    place: PlaceOut


class QueryOut(BaseModel):
    map: str
    query_modality: Modality | Literal["descriptor"]
    query_format: str = Field(examples=["jpeg"])
    query_point_layout: PointLayout | None = Field(None, description="The layout a headerless query was read with.")
    k: int
    results: list[HitOut]
    damaged_places: list[int] = Field(description="Places of the map whose stored descriptor is damaged: no answer"
                                      " holds them, so one may lack its true nearest place while this is not empty"
                                      " (GET /v1/maps/{name} shows them).", examples=[[]])
    warnings: list[str] = Field(default_factory=list, description="What may make the answer wrong although the query"
                                " was valid, e.g. a camera in the query's profile the map's profile lacks.")

    @classmethod
    def of(cls, map_name: str, modality: str, fmt: str, k: int, hits: list[Hit], damaged: list[int],
           layout: str | None = None, warnings: list[str] | None = None) -> QueryOut:
        results = [HitOut(rank=i + 1, distance=h.distance, place=PlaceOut.of(h.place, map_name))
                   for i, h in enumerate(hits)]
        return cls(map=map_name, query_modality=modality, query_format=fmt,  # type: ignore[arg-type]
                   query_point_layout=layout, k=k, results=results, damaged_places=damaged, warnings=warnings or [])


class JobError(BaseModel):
    line: int
    file: str
    error: str


JOB_STATUS_DOC = ("queued, running; paused: a storage error (a full disk) stopped it, it retries by itself and goes on"
                  " when writes succeed again (`note` says why); then done, failed (the cause is an error of line 0),"
                  " cancelled (by POST /v1/jobs/{id}/cancel; the places it added stay), or map deleted (the map was"
                  " deleted before the job finished; the job's record stays).")
JobStatus = Literal["queued", "running", "paused", "done", "failed", "cancelled", "map deleted"]


class JobOut(BaseModel):
    id: str
    map: str
    kind: Literal["places", "georeferenced"] = Field(description="places: files and places.csv; georeferenced:"
                                                     " point-cloud tiles and trajectory.csv, cut per pose.")
    status: JobStatus = Field(description=JOB_STATUS_DOC)
    note: str | None = Field(None, description="Why a paused job waits (the storage error, naming the folder).")
    total: int = Field(description="Rows in the manifest.")
    processed: int = Field(description="Rows done, in archive order; never goes back, also across restarts.")
    added: int = Field(description="Places the job added (recorded with its id); they stay if it is cancelled.")
    existing: int = Field(description="Rows whose place was already in the map (same file and pose).")
    failed: int = Field(description="Rows that failed; added + existing + failed = processed.")
    errors: list[JobError] = Field(description="The first rows that failed, with the reason.")
    starts: int = Field(description="Times the job was started; above 1 after a restart resumed it.")
    created_at: float
    finished_at: float | None

    @classmethod
    def of(cls, job: JobRecord, paused: str | None = None) -> JobOut:
        """The job as its record has it; `paused`: the storage error a running job waits on (JobRunner.paused)."""
        status = "paused" if paused is not None and job.status == "running" else job.status
        return cls(id=job.id, map=job.map_name, kind=job.kind, status=status, total=job.total,  # type: ignore[arg-type]
                   note=paused if status == "paused" else None, processed=job.processed, added=job.added,
                   existing=job.existing, failed=job.failed, errors=[JobError(**e) for e in job.errors],
                   starts=job.starts, created_at=job.created_at, finished_at=job.finished_at)


class JobList(BaseModel):
    jobs: list[JobOut] = Field(description="Newest first.")
    total: int = Field(description="Jobs that match the filters.")
    offset: int
    limit: int
