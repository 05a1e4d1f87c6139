"""Real LiDAR maps through the HTTP API: georeferenced LAS/LAZ tiles and a trajectory become a map (a job with
per-line errors), a georeferenced query is refused without its sensor pose and encoded in the sensor frame with it,
and headerless scans are read with their layout or refused when it is ambiguous."""

from __future__ import annotations

import io
import time

import numpy as np
import pytest

from service.georef import to_world_frame
from tests.service.conftest import admin, png_bytes
from tests.service.test_georef import las_bytes
from tests.service.test_jobs import tar_archive
from tests.service.test_layouts import kitti, nuscenes_like

E0, N0 = 500_000.0, 5_000_000.0  # the LAS offsets of tests/service/test_georef.py
POSE = {"northing": N0 + 60.0, "easting": E0 + 80.0, "height": 101.73, "yaw": 0.7}


@pytest.fixture(scope="module")
def world() -> np.ndarray:
    placed = to_world_frame(kitti(0), POSE["northing"], POSE["easting"], POSE["height"], POSE["yaw"])
    return np.round(placed, 3)  # on the tiles' 1 mm grid


def _wait(client, job_id: str) -> dict:
    deadline = time.monotonic() + 60
    while (job := client.get(f"/v1/jobs/{job_id}").json())["status"] not in ("done", "failed"):
        assert time.monotonic() < deadline, job
        time.sleep(0.05)
    return job


def _encode(client, data: bytes, name: str = "scan.bin", **fields: str) -> list[float]:
    answer = client.post("/v1/encode", files={"file": (name, data)}, data=fields)
    assert answer.status_code == 200, answer.text
    return answer.json()["descriptor"]


def _cosine(a: list[float], b: list[float]) -> float:
    return float(np.dot(a, b) / np.linalg.norm(a) / np.linalg.norm(b))


def test_tiles_and_a_trajectory_become_a_map_that_answers_queries(client, world: np.ndarray) -> None:
    west, east = world[world[:, 0] < E0 + 80], world[world[:, 0] >= E0 + 80]  # the scan split over two tiles
    trajectory = ("northing,easting,height,yaw,tags\n"
                  f"{POSE['northing']},{POSE['easting']},{POSE['height']},{POSE['yaw']},"
                  "\"{\"\"run\"\": \"\"survey\"\"}\"\n"
                  f"{N0 + 5000},{E0},100,0,\n"  # outside every tile
                  f"{POSE['northing']},{POSE['easting']},{POSE['height'] + 500},0,\n").encode()  # nothing in range
    archive = tar_archive({"tiles/west.las": las_bytes(west, "1.2"),
                           "tiles/east.laz": las_bytes(east, "1.4", compress=True), "trajectory.csv": trajectory})
    assert client.post("/v1/maps", json={"name": "survey", "modality": "cloud"}, headers=admin()).status_code == 201
    submitted = client.post("/v1/maps/survey/places/georeferenced", files={"archive": ("a.tar", archive)},
                            headers=admin())
    assert submitted.status_code == 202, submitted.text
    assert submitted.json()["kind"] == "georeferenced" and submitted.json()["total"] == 3
    job = _wait(client, submitted.json()["id"])
    assert (job["status"], job["added"], job["failed"]) == ("done", 1, 2), job
    assert [(e["line"], e["file"]) for e in job["errors"]] == [(3, "trajectory.csv"), (4, "trajectory.csv")]
    assert "outside every tile" in job["errors"][0]["error"] and "line 3" in job["errors"][0]["error"]
    place = client.get("/v1/maps/survey/places").json()["places"][0]
    assert (place["northing"], place["easting"], place["tags"]) == (
        POSE["northing"], POSE["easting"], {"run": "survey"}
    )

    # The cut is the scan again (up to the tiles' 1 mm grid): the scan in its own frame finds it, the same encoding.
    scan = kitti(0).tobytes()
    hit = client.post("/v1/maps/survey/query", files={"file": ("scan.bin", scan)}).json()["results"][0]
    assert hit["place"]["id"] == place["id"]
    descriptor = _encode(client, scan)
    stored = client.post("/v1/maps/survey/query/descriptor", json={"descriptor": descriptor, "k": 1}).json()
    assert stored["results"][0]["distance"] < 1e-2 * np.linalg.norm(descriptor)

    # The same map, whole, as a georeferenced query: refused without its pose, the scan's encoding with it.
    laz = las_bytes(world, "1.4", compress=True)
    refused = client.post("/v1/encode", files={"file": ("map.laz", laz)})
    assert refused.status_code == 422 and "origin_northing" in refused.json()["error"]
    assert "georeferenced" in refused.json()["error"]
    origin = {f"origin_{key}": str(value) for key, value in POSE.items()}
    assert _cosine(_encode(client, laz, "map.laz", **origin), descriptor) > 0.9999
    partial = client.post("/v1/encode", files={"file": ("map.laz", laz)}, data={"origin_northing": "1"})
    assert partial.status_code == 422 and "missing ['origin_easting'" in partial.json()["error"]


def test_georeferenced_jobs_are_refused_for_image_maps_and_bad_archives(client) -> None:
    client.post("/v1/maps", json={"name": "photos", "modality": "image"}, headers=admin())
    client.post("/v1/maps", json={"name": "lidar", "modality": "cloud"}, headers=admin())
    trajectory = b"northing,easting,height,yaw\n0,0,0,0\n"
    archive = tar_archive({"t.las": las_bytes(np.array([[E0, N0, 0.0, 0.5]])), "trajectory.csv": trajectory})
    answer = client.post("/v1/maps/photos/places/georeferenced", files={"archive": ("a.tar", archive)}, headers=admin())
    assert answer.status_code == 422 and "image places" in answer.json()["error"]
    cases = {
        tar_archive({"trajectory.csv": trajectory}): "no tiles",
        tar_archive({"t.las": las_bytes(np.array([[E0, N0, 0.0, 0.5]]))}): "no trajectory.csv",
        tar_archive({"t.las": b"LASF", "trajectory.csv": b"northing,easting,yaw\n0,0,0\n"}):
            "lacks the columns ['height']",
    }
    for data, message in cases.items():
        answer = client.post("/v1/maps/lidar/places/georeferenced", files={"archive": ("a.tar", data)}, headers=admin())
        assert answer.status_code == 422 and message in answer.json()["error"], answer.json()


def test_a_damaged_tile_fails_the_job_naming_it(client) -> None:
    client.post("/v1/maps", json={"name": "lidar", "modality": "cloud"}, headers=admin())
    archive = tar_archive({"good.las": las_bytes(np.array([[E0, N0, 0.0, 0.5]])), "bad.laz": b"LASF" + b"\0" * 300,
                    "trajectory.csv": b"northing,easting,height,yaw\n0,0,0,0\n"})
    submitted = client.post("/v1/maps/lidar/places/georeferenced", files={"archive": ("a.tar", archive)},
                            headers=admin())
    job = _wait(client, submitted.json()["id"])
    assert job["status"] == "failed" and "bad.laz" in job["errors"][-1]["error"], job


def test_headerless_scans_are_read_with_their_layout_or_refused(client) -> None:
    scan = kitti(1, 20_000)  # 20000 points: the length fits 4 and 5 floats a point
    nusc = nuscenes_like(scan)
    answer = client.post("/v1/encode", files={"file": ("n.pcd.bin", nusc.tobytes())})
    assert answer.status_code == 200 and answer.json()["point_layout"] == "xyzir", answer.text
    as_kitti = client.post("/v1/encode", files={"file": ("k.bin", scan.tobytes())}).json()
    assert as_kitti["point_layout"] == "xyzi" and as_kitti["format"] == "bin"
    np.testing.assert_allclose(answer.json()["descriptor"], as_kitti["descriptor"], atol=1e-5)  # same x, y, z

    # Every value 0 or 1: read as 4 or as 5 values a point, the columns fit both signatures and neither stands apart.
    ambiguous = np.random.default_rng(0).integers(0, 2, (400, 5)).astype("<f4")
    refused = client.post("/v1/encode", files={"file": ("a.bin", ambiguous.tobytes())})
    assert refused.status_code == 422, refused.text
    assert "xyzi" in refused.json()["error"] and "xyzir" in refused.json()["error"]
    assert "point_layout" in refused.json()["error"]
    declared = client.post("/v1/encode", files={"file": ("a.bin", ambiguous.tobytes())}, data={"point_layout": "xyzir"})
    assert declared.status_code == 200 and declared.json()["point_layout"] == "xyzir"

    # A map's layout is the default of its uploads and queries.
    client.post("/v1/maps", json={"name": "nusc", "modality": "cloud", "point_layout": "xyzir"}, headers=admin())
    added = client.post("/v1/maps/nusc/places", files={"file": ("a.bin", ambiguous.tobytes())},
                        data={"northing": "0", "easting": "0"}, headers=admin())
    assert added.status_code == 201, added.text
    query = client.post("/v1/maps/nusc/query", files={"file": ("a.bin", ambiguous.tobytes())}).json()
    assert query["query_point_layout"] == "xyzir" and query["results"][0]["distance"] == pytest.approx(0, abs=1e-5)
    bad = client.post("/v1/encode", files={"file": ("a.bin", ambiguous.tobytes())}, data={"point_layout": "xyzw"})
    assert bad.status_code == 422
    image = client.post("/v1/encode", files={"file": ("a.png", png_bytes(0))}, data={"point_layout": "xyzir"})
    assert image.status_code == 200 and image.json()["point_layout"] is None


def test_a_maps_virtual_lidar_is_applied_to_its_cuts_and_to_georeferenced_queries(client, world: np.ndarray) -> None:
    from service.georef import TileMap, decode_tile, visible
    from service.store import Pose

    lidar = {"beams": 32, "top_deg": 10.67, "bottom_deg": -30.67, "azimuth_steps": 1024}
    tile = las_bytes(world, "1.4", compress=True)
    trajectory = (f"northing,easting,height,yaw\n{POSE['northing']},{POSE['easting']},{POSE['height']},"
                  f"{POSE['yaw']}\n").encode()
    body = {"name": "scanned", "modality": "cloud", "profile": {"virtual_lidar": lidar}}
    assert client.post("/v1/maps", json=body, headers=admin()).status_code == 201
    assert client.get("/v1/maps/scanned").json()["profile"]["virtual_lidar"] == lidar
    job = client.post("/v1/maps/scanned/places/georeferenced", files={"archive": ("a.tar", tar_archive({"t.laz": tile,
                      "trajectory.csv": trajectory}))}, headers=admin()).json()
    assert _wait(client, job["id"])["added"] == 1
    # The stored place is the encoding of what that LiDAR would see of the cut, computed here independently.
    cut = TileMap([("t.laz", decode_tile(tile, "t.laz"))]).cut(Pose(**POSE), [0.0, -22.0, -4.0, 44.0, 22.0, 18.0])
    seen = visible(cut, lidar)
    assert 0 < len(seen) < len(cut)
    buffer = io.BytesIO()
    np.save(buffer, seen)
    expected = _encode(client, buffer.getvalue(), "seen.npy")
    hit = client.post("/v1/maps/scanned/query/descriptor", json={"descriptor": expected, "k": 1}).json()["results"][0]
    assert hit["distance"] < 1e-4
    # A georeferenced query given its origin goes through the map's virtual LiDAR too.
    origin = {f"origin_{key}": str(value) for key, value in POSE.items()}
    answer = client.post("/v1/maps/scanned/query", files={"file": ("map.laz", tile)}, data=origin).json()
    assert answer["results"][0]["distance"] < 1e-3
