"""Garbage that was accepted and real files that got misleading answers (issue 34, items 11 and 12): each is
refused with a message naming the file and the problem, or handled right."""

from __future__ import annotations

import io
import json
import struct
import zlib

import numpy as np
import pytest

from service.archives import parse_pose
from service.errors import BadInput
from service.formats import Limits, decode
from service.georef import TileMap
from service.store import Pose
from tests.service.conftest import DIM, POINT_CLOUD_RANGE, admin, cloud_array, png_bytes
from tests.service.formats_util import las_bytes, npy_of

LIMITS = Limits(max_points=2_000_000, max_image_pixels=50_000_000)


def _encode(client, name: str, data: bytes, **form: str):
    return client.post("/v1/encode", files={"file": (name, data)}, data=form)


def _map(client, name: str, modality: str, profile: dict | None = None) -> None:
    body = {"name": name, "modality": modality, **({"profile": profile} if profile else {})}
    assert client.post("/v1/maps", json=body, headers=admin()).status_code == 201


def truncated_png(width: int = 5000, height: int = 5000, rows: int = 10) -> bytes:
    """A PNG whose zlib stream is complete but holds only `rows` of its rows (PIL filled the rest black)."""
    def chunk(kind: bytes, payload: bytes) -> bytes:
        return struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", zlib.crc32(kind + payload))

    raw = b"".join(b"\0" + bytes([128]) * (3 * width) for _ in range(rows))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))


# --- item 11: garbage accepted --------------------------------------------------------------------------------


def test_a_truncated_png_is_refused_naming_the_file(client) -> None:
    answer = _encode(client, "cut.png", truncated_png())
    assert answer.status_code == 422, answer.text
    assert answer.json()["error"].startswith("cut.png: the PNG's image data ends after"), answer.text
    assert "5000 x 5000" in answer.json()["error"] and "truncated" in answer.json()["error"]
    assert _encode(client, "whole.png", png_bytes(1)).status_code == 200  # a whole PNG still decodes


def test_zero_bytes_are_not_997_points_at_the_origin(client) -> None:
    answer = _encode(client, "zeros.bin", bytes(11_964))
    assert answer.status_code == 422, answer.text
    assert answer.json()["error"] == ("zeros.bin (BIN xyz): all 997 points lie at one location (0, 0, 0); not a"
                                      " point cloud")
    same = npy_of(np.tile([[5.0, 1.0, 2.0]], (50, 1)))
    assert "all 50 points lie at one location (5, 1, 2)" in _encode(client, "same.npy", same).json()["error"]


@pytest.mark.parametrize("value", [0.0, float("nan"), float("inf")])
def test_a_las_scale_of_zero_or_not_finite_is_refused(client, value: float) -> None:
    data = bytearray(las_bytes(cloud_array(0).astype(np.float64)))
    struct.pack_into("<d", data, 139, value)  # the y scale
    answer = _encode(client, "scale.las", bytes(data))
    assert answer.status_code == 422, answer.text
    assert answer.json()["error"] == (f"scale.las is not a valid LAS point cloud: the y scale is {value}; a scale must"
                                      " be a finite non-zero number")


def test_a_descriptor_of_booleans_is_refused(client) -> None:
    _map(client, "m", "cloud")
    answer = client.post("/v1/maps/m/query/descriptor", json={"descriptor": [True] * DIM})
    assert answer.status_code == 422 and "descriptor.0" in answer.json()["error"], answer.text
    assert client.post("/v1/maps/m/query/descriptor", json={"descriptor": [1] * DIM}).status_code == 200  # ints are


def test_an_empty_k_is_refused_not_read_as_the_default(client) -> None:
    _map(client, "m", "cloud")
    files = {"file": ("q.npy", npy_of(cloud_array(0)))}
    answer = client.post("/v1/maps/m/query", files=files, data={"k": ""})
    assert answer.status_code == 422 and answer.json()["error"] == (
        "form field(s) k are empty: give a value or leave the field out"), answer.text
    assert client.post("/v1/maps/m/query", files=files, data={"k": "2"}).json()["k"] == 2


@pytest.mark.parametrize("value", [1e308, -1e308, 1.5e7])
def test_coordinates_beyond_1e7_m_are_refused_everywhere(client, value: float) -> None:
    _map(client, "m", "cloud")
    cloud = {"file": ("c.npy", npy_of(cloud_array(0)))}
    place = client.post("/v1/maps/m/places", files=cloud, data={"northing": value, "easting": 0}, headers=admin())
    assert place.status_code == 422 and "northing" in place.json()["error"], place.text
    height = client.post("/v1/maps/m/places", files=cloud, data={"northing": 0, "easting": 0, "height": value},
                         headers=admin())
    assert height.status_code == 422 and "height" in height.json()["error"], height.text
    prior = {"prior_northing": value, "prior_easting": 0, "prior_radius": 10}
    assert client.post("/v1/maps/m/query", files=cloud, data=prior).status_code == 422
    origin = {"origin_northing": 0, "origin_easting": value, "origin_height": 0, "origin_yaw": 0}
    assert _encode(client, "c.npy", npy_of(cloud_array(0)), **origin).status_code == 422
    body = {"descriptor": [0.1] * DIM, "prior": {"northing": value, "easting": 0.0, "radius": 5.0}}
    assert client.post("/v1/maps/m/query/descriptor", json=body).status_code == 422
    with pytest.raises(BadInput, match=r"places.csv line 2: northing .* is beyond the 1e\+07 m"):
        parse_pose({"northing": repr(value), "easting": "0"}, "places.csv line 2", ("northing", "easting"))
    ok = client.post("/v1/maps/m/places", files=cloud, data={"northing": 5_800_000.0, "easting": 0}, headers=admin())
    assert ok.status_code == 201, ok.text


# --- item 12: misleading messages on real files ---------------------------------------------------------------


def _las_with_vlr(points: np.ndarray, record_id: int, payload: bytes) -> bytes:
    import laspy

    las = laspy.create(point_format=3, file_version="1.2")
    las.header.scales, las.header.offsets = [0.001] * 3, [0.0] * 3
    las.x, las.y, las.z = points[:, 0], points[:, 1], points[:, 2]
    las.vlrs.append(laspy.VLR(user_id="LASF_Projection", record_id=record_id, record_data=payload))
    buffer = io.BytesIO()
    las.write(buffer)
    return buffer.getvalue()


def _geokeys(horizontal: int | None, vertical: int | None, projected: int | None = None) -> bytes:
    """A GeoKeyDirectory: projected model, then ProjectedCSTypeGeoKey, ProjLinearUnitsGeoKey, VerticalUnitsGeoKey
    where given."""
    keys = [(1024, 0, 1, 1)] + [(key, 0, 1, value) for key, value in ((3072, projected), (3076, horizontal),
                                                                      (4099, vertical)) if value]
    return struct.pack(f"<{4 + 4 * len(keys)}H", 1, 1, 0, len(keys), *[v for key in keys for v in key])


WKT_FTUS = ('COMPD_CS["NAD83 / California zone 3 (ftUS) + NAVD88 height (ftUS)",PROJCS["NAD83 / California zone 3'
            ' (ftUS)",GEOGCS["NAD83",DATUM["North_American_Datum_1983",SPHEROID["GRS 1980",6378137,298.257222101]],'
            'PRIMEM["Greenwich",0],UNIT["degree",0.0174532925199433]],PROJECTION["Lambert_Conformal_Conic_2SP"],'
            'PARAMETER["false_easting",6561666.667],UNIT["US survey foot",0.304800609601219],AXIS["Easting",EAST]],'
            'VERT_CS["NAVD88 height (ftUS)",VERT_DATUM["North American Vertical Datum 1988",2005],'
            'UNIT["US survey foot",0.304800609601219]]]')


@pytest.mark.parametrize(("record_id", "payload", "factors"), [
    (34735, _geokeys(9002, 9002), (0.3048, 0.3048)),
    (34735, _geokeys(9003, None), (1200 / 3937, 1200 / 3937)),  # no vertical key: the horizontal unit
    (34735, _geokeys(9002, 9001), (0.3048, 1.0)),
    (2112, WKT_FTUS.encode() + b"\0", (0.304800609601219, 0.304800609601219)),
    (34735, _geokeys(9001, 9001), (1.0, 1.0)),
    (34735, _geokeys(None, None, projected=2227), (1200 / 3937, 1200 / 3937)),  # California zone 3 (ftUS)
    (34735, _geokeys(None, None, projected=32633), (1.0, 1.0)),  # UTM zone 33N
], ids=["foot", "us-survey-foot-horizontal-only", "foot-over-metres", "wkt-us-survey-foot", "metres",
        "epsg-code-in-us-survey-feet", "epsg-code-in-metres"])
def test_a_las_in_feet_is_converted_to_metres(record_id: int, payload: bytes, factors: tuple[float, float]) -> None:
    points = cloud_array(3).astype(np.float64)
    decoded = decode(_las_with_vlr(points, record_id, payload), LIMITS, "feet.las")
    scale = np.array([factors[0], factors[0], factors[1]])
    np.testing.assert_allclose(decoded.array[:, :3], np.round(points[:, :3], 3) * scale, rtol=1e-12, atol=1e-9)
    assert decoded.precision == pytest.approx(0.001 * max(factors))


def test_a_las_in_a_unit_it_cannot_convert_is_refused_naming_it() -> None:
    with pytest.raises(BadInput, match=r"k\.las is not a valid LAS .*ProjLinearUnitsGeoKey is unit code 9036"):
        decode(_las_with_vlr(cloud_array(3).astype(np.float64), 34735, _geokeys(9036, None)), LIMITS, "k.las")


def test_a_las_whose_epsg_code_is_unknown_or_not_projected_is_refused() -> None:
    points = cloud_array(3).astype(np.float64)
    with pytest.raises(BadInput, match=r"EPSG:30000 \(ProjectedCSTypeGeoKey\), which the EPSG database does not know"):
        decode(_las_with_vlr(points, 34735, _geokeys(None, None, projected=30000)), LIMITS, "x.las")
    with pytest.raises(BadInput, match=r"EPSG:4326 .* is not a projected CRS"):
        decode(_las_with_vlr(points, 34735, _geokeys(None, None, projected=4326)), LIMITS, "x.las")


def test_a_query_cloud_wider_than_2_km_is_accepted_given_its_pose_as_a_job_cut_is(client) -> None:
    e0, n0 = 500_000.0, 5_000_000.0
    grid = np.arange(0.0, 3000.0, 25.0)
    east, north = np.meshgrid(e0 + grid, n0 + grid)
    far = np.column_stack([east.ravel(), north.ravel(), np.full(east.size, 100.0)])
    near = cloud_array(4).astype(np.float64)[:, :3] + [e0 + 1500.0, n0 + 1500.0, 100.0]
    world = np.vstack([far, near])
    origin = {"origin_northing": n0 + 1500.0, "origin_easting": e0 + 1500.0, "origin_height": 100.0, "origin_yaw": 0.0}
    answer = _encode(client, "wide.npy", npy_of(world), **origin)
    assert answer.status_code == 200, answer.text
    pose = Pose(northing=n0 + 1500.0, easting=e0 + 1500.0, height=100.0, yaw=0.0)
    tiles = TileMap([("wide.npy", decode(npy_of(world), LIMITS, "wide.npy"))])
    assert len(tiles.cut(pose, POINT_CLOUD_RANGE)) > 0  # the job's path accepts the same pose
    local = _encode(client, "local.npy", npy_of(cloud_array(4)), **origin)  # a LiDAR-frame cloud given a pose
    assert local.status_code == 422 and "lies outside the cloud" in local.json()["error"], local.text
    assert "LiDAR frame already" in local.json()["error"]


def test_a_cut_emptied_by_the_virtual_lidar_says_so_naming_the_row() -> None:
    flat = np.random.default_rng(0).uniform(0, 40, (500, 2)) + np.array([1000.0, 2000.0])
    ground = np.column_stack([flat, np.full(500, 10.0)])
    tiles = TileMap([("t.npy", decode(npy_of(ground), LIMITS, "t.npy"))])
    pose = Pose(northing=2020.0, easting=1001.0, height=11.0, yaw=0.0)
    assert len(tiles.cut(pose, POINT_CLOUD_RANGE)) > 0
    up = {"beams": 4, "top_deg": 80.0, "bottom_deg": 60.0, "azimuth_steps": 360}  # sees only the sky
    with pytest.raises(BadInput, match=r"trajectory\.csv line 7: \d+ tile point\(s\) lie within the encoder's range"
                       r" of the pose \(northing 2020\.000.*none within the virtual LiDAR's field of view"):
        tiles.cut(pose, POINT_CLOUD_RANGE, where="trajectory.csv line 7", lidar=up)


CAMERA = {"width": 40, "height": 30, "fx": 20.0, "fy": 20.0, "cx": 19.5, "cy": 14.5}


def test_a_query_camera_the_map_lacks_is_named_in_a_warning(client) -> None:
    _map(client, "plain", "image")
    image = png_bytes(5)
    assert client.post("/v1/maps/plain/places", files={"file": ("a.png", image)}, data={"northing": 0, "easting": 0},
                       headers=admin()).status_code == 201
    plain = client.post("/v1/maps/plain/query", files={"file": ("a.png", image)}).json()
    assert plain["warnings"] == [] and plain["results"][0]["distance"] < 1e-4
    stated = client.post("/v1/maps/plain/query", files={"file": ("a.png", image)},
                         data={"profile": json.dumps({"camera": CAMERA})}).json()
    assert stated["warnings"] and "the query's profile has a camera but the map's has none" in stated["warnings"][0]


def test_a_null_camera_in_a_request_clears_the_map_s_camera(client) -> None:
    _map(client, "cam", "image", {"camera": CAMERA})
    image = png_bytes(6)
    assert client.post("/v1/maps/cam/places", files={"file": ("a.png", image)}, data={"northing": 0, "easting": 0},
                       headers=admin()).status_code == 201
    same = client.post("/v1/maps/cam/query", files={"file": ("a.png", image)}).json()
    assert same["warnings"] == [] and same["results"][0]["distance"] < 1e-4
    cleared = client.post("/v1/maps/cam/query", files={"file": ("a.png", image)},
                          data={"profile": json.dumps({"camera": None})}).json()
    assert cleared["results"][0]["distance"] > 1e-4  # encoded as a centre crop, not through the map's camera
    assert "this query cleared it" in cleared["warnings"][0]
