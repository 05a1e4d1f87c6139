"""`vxp bench georef`: retrieval from a georeferenced LAZ map against retrieval from per-scan maps, written to
benchmarks/georef.md.

For every run of a synthetic town (a place dataset written by `vxp synth`, with its truth.csv), two cloud maps are
built through the service (the real app, in process, over a temporary store):

- per-scan: the run's scans as they were recorded, added by a bulk job (places.csv + the .bin files);
- georeferenced: the run's scans moved into the world by their noise-free LiDAR poses, merged, written as LAZ tiles
  (LAS 1.4, 1 mm scale) at UTM-like coordinates (+500,000 m easting, +5,000,000 m northing), and cut again at the
  same poses by a georeferenced job (tiles + trajectory.csv; service/georef.py). A cut holds the points of every
  scan that saw that stretch of street: denser than one scan, and with what the LiDAR could not see from there;
- georeferenced + virtual LiDAR: the same job on a map whose profile has the town's LiDAR as `virtual_lidar`
  (read from the town's synth_config.yaml), so each cut keeps what that LiDAR would have seen from the pose.

The images of every run are encoded by the service's /v1/encode. 2D-3D (image queries) and 3D-3D (per-scan cloud
queries) are then evaluated against both kinds of database in the dataset's own protocol (model/eval/recall.py:
queries in the test regions, every ordered pair of runs, positives by the samples' positions).
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import tarfile
import tempfile
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from common.fsio import add_tar_member
from common.report import command, table, write_report
from model.data.format import PlaceDataset, load_cloud, read_dataset
from model.eval.recall import Evaluation, RunSamples, evaluate_run_pairs
from model.synth.lidar import VERTICAL_FOV_DEG
from service.georef import to_world_frame
from service.main import create_app
from service.settings import Settings
from service.store import Store
from vxp.bench import machine

OFFSET_EASTING, OFFSET_NORTHING = 500_000.0, 5_000_000.0
TOKEN = "bench-georef"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", type=Path, default=Path("data/town-small"), help="synthetic town (vxp synth)")
    parser.add_argument("--artifacts", type=Path, default=Path("demo/artifacts"), help="artifact folder to serve")
    parser.add_argument("--lidar-height", type=float, default=1.85,
                        help="the LiDAR origin above the road, metres (the synthetic rig's)")
    parser.add_argument("--tile-size", type=float, default=200.0, help="tile side, metres")
    parser.add_argument("--threads", type=int, default=2, help="encoder threads of the service")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/georef.md"))


def _truth(dataset: PlaceDataset, run: str) -> dict[int, tuple[float, float, float]]:
    """timestamp_us -> (northing, easting, yaw) of the LiDAR's vehicle pose, noise-free (the synthetic truth.csv)."""
    path = dataset.root / "runs" / run / "truth.csv"
    with open(path, newline="") as handle:
        return {int(row["timestamp_us"]): (float(row["scan_northing"]), float(row["scan_easting"]),
                                           float(row["scan_yaw"])) for row in csv.DictReader(handle)}


def _laz(points: np.ndarray) -> bytes:
    import laspy

    las = laspy.create(point_format=6, file_version="1.4")
    las.header.scales = [0.001] * 3
    las.header.offsets = [OFFSET_EASTING, OFFSET_NORTHING, 0.0]
    las.x, las.y, las.z = points[:, 0], points[:, 1], points[:, 2]
    las.intensity = np.round(np.clip(points[:, 3], 0, 1) * 65535).astype(np.uint16)
    buffer = io.BytesIO()
    las.write(buffer, do_compress=True, laz_backend=laspy.LazBackend.Lazrs)
    return buffer.getvalue()


def _tar(members: dict[str, bytes]) -> bytes:
    buffer = io.BytesIO()
    with tarfile.open(fileobj=buffer, mode="w") as tar:
        for name, data in members.items():
            add_tar_member(tar, name, data)
    return buffer.getvalue()


def _archives(dataset: PlaceDataset, run: str, lidar_height: float, tile_size: float) -> tuple[bytes, bytes, dict]:
    """(per-scan bulk archive, georeferenced archive, stats) of one run; places are tagged with their row."""
    truth = _truth(dataset, run)
    indices = dataset.run_indices(run)
    manifest = ["file,northing,easting,tags"]
    trajectory = ["northing,easting,height,yaw,tags"]
    scans, world = {}, []
    for row, i in enumerate(indices):
        sample = dataset.samples[int(i)]
        tag = json.dumps({"row": str(row)}).replace('"', '""')
        scans[f"scans/{row:05d}.bin"] = sample.cloud.read_bytes()
        manifest.append(f'scans/{row:05d}.bin,{sample.northing},{sample.easting},"{tag}"')
        northing, easting, yaw = truth[sample.timestamp_us]
        northing, easting = northing + OFFSET_NORTHING, easting + OFFSET_EASTING
        trajectory.append(f'{northing:.3f},{easting:.3f},{lidar_height},{yaw!r},"{tag}"')
        world.append(to_world_frame(load_cloud(sample.cloud), northing, easting, lidar_height, yaw))
    points = np.concatenate(world)
    cells = np.floor((points[:, :2] - [OFFSET_EASTING, OFFSET_NORTHING]) / tile_size).astype(np.int64)
    tiles = {}
    for cell in tqdm(np.unique(cells, axis=0), desc=f"{run}: LAZ tiles", unit="tile", leave=False):
        inside = (cells == cell).all(axis=1)
        tiles[f"tiles/{run}_{cell[0]}_{cell[1]}.laz"] = _laz(points[inside])
    per_scan = _tar({"places.csv": ("\n".join(manifest) + "\n").encode(), **scans})
    georeferenced = _tar({"trajectory.csv": ("\n".join(trajectory) + "\n").encode(), **tiles})
    stats = {"scans": len(indices), "points": len(points), "tiles": len(tiles),
             "laz_mb": sum(len(t) for t in tiles.values()) / 1e6}
    return per_scan, georeferenced, stats


def synthetic_lidar(dataset: PlaceDataset) -> dict[str, float]:
    """The town's LiDAR scan pattern as a virtual_lidar profile part (its synth_config.yaml and beam layout)."""
    import yaml

    lidar = yaml.safe_load((dataset.root / "synth_config.yaml").read_text())["lidar"]
    top, bottom = VERTICAL_FOV_DEG[int(lidar["beams"])]
    return {"beams": int(lidar["beams"]), "top_deg": top, "bottom_deg": bottom,
            "azimuth_steps": int(lidar["azimuth_steps"])}


# database kind -> (upload path, whether the map's profile has the town's LiDAR as virtual_lidar)
KINDS = {"per-scan": ("bulk", False), "georeferenced": ("georeferenced", False),
         "georeferenced + virtual LiDAR": ("georeferenced", True)}


def _wait(client, job_id: str) -> dict:
    while (job := client.get(f"/v1/jobs/{job_id}").json())["status"] not in ("done", "failed"):
        time.sleep(0.2)
    if job["status"] != "done" or job["failed"]:
        raise SystemExit(f"vxp bench georef: job {job_id} {job['status']}: {job['errors'][:3]}")
    return job


def _map_descriptors(store_folder: Path, names: list[str], dim: int) -> dict[str, np.ndarray]:
    """Each map's descriptors in row order (its places' `row` tags), read from the store after the service closed."""
    store = Store(store_folder)
    try:
        out = {}
        for name in names:
            record = store.get_map(name)
            ids, vectors, _ = store.descriptors(record.id, dim)
            rows = store.places_by_id(record.id, ids.tolist())
            order = np.argsort([int(rows[int(i)].tags["row"]) for i in ids])
            out[name] = vectors[order]
        return out
    finally:
        store.close()


def run(args: argparse.Namespace) -> int:
    from fastapi.testclient import TestClient

    dataset = read_dataset(args.data)
    runs = {run: RunSamples.from_dataset(dataset, run) for run in dataset.runs}
    headers = {"Authorization": f"Bearer {TOKEN}"}
    stats, seconds = {}, dict.fromkeys(KINDS, 0.0)
    lidar = synthetic_lidar(dataset)
    images: dict[str, np.ndarray] = {}
    with tempfile.TemporaryDirectory(prefix="vxp-bench-georef-") as tmp:
        settings = Settings(artifacts=args.artifacts, store=Path(tmp), admin_token=TOKEN, threads=args.threads)
        with TestClient(create_app(settings)) as client:
            while client.get("/v1/ready").status_code != 200:
                time.sleep(0.1)
            dim = client.get("/v1/ready").json()["descriptor_dim"]
            for run in dataset.runs:
                per_scan, georeferenced, stats[run] = _archives(dataset, run, args.lidar_height, args.tile_size)
                archives = {"bulk": per_scan, "georeferenced": georeferenced}
                for k, (kind, (path, virtual)) in enumerate(KINDS.items()):
                    name, archive = f"{run}-{k}", archives[path]
                    profile = {"virtual_lidar": lidar} if virtual else {}
                    client.post("/v1/maps", json={"name": name, "modality": "cloud", "profile": profile},
                                headers=headers)
                    start = time.perf_counter()
                    job = client.post(f"/v1/maps/{name}/places/{path}", files={"archive": ("a.tar", archive)},
                                      headers=headers).json()
                    _wait(client, job["id"])
                    seconds[kind] += time.perf_counter() - start
                rows = []
                for i in tqdm(dataset.run_indices(run), desc=f"{run}: images", unit="img", leave=False):
                    path = dataset.samples[int(i)].image
                    answer = client.post("/v1/encode", files={"file": (path.name, path.read_bytes())})
                    rows.append(answer.json()["descriptor"])
                images[run] = np.asarray(rows, dtype=np.float32)
        maps = _map_descriptors(Path(tmp), [f"{r}-{k}" for r in dataset.runs for k in range(len(KINDS))], dim)
    databases = {kind: {run: maps[f"{run}-{k}"] for run in dataset.runs} for k, kind in enumerate(KINDS)}
    queries = {"2D-3D": images, "3D-3D": databases["per-scan"]}  # images, and the scans as recorded
    results = {(mode, kind): evaluate_run_pairs(queries[mode], database, runs, dataset.header.eval,
                                                pairs=dataset.header.eval_pairs)
               for mode in queries for kind, database in databases.items()}
    print(write_report(args.out, _report(args, dataset, results, stats, seconds, lidar)))
    return 0


def _report(args: argparse.Namespace, dataset: PlaceDataset, results: dict[tuple[str, str], Evaluation],
            stats: dict[str, dict], seconds: dict[str, float], lidar: dict[str, float]) -> str:
    import subprocess

    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                            check=False).stdout.strip()
    manifest = json.loads((args.artifacts / "manifest.json").read_text())
    scans = sum(s["scans"] for s in stats.values())
    lines = [
        "# A georeferenced LAZ map against per-scan maps",
        "",
        (f"`{command('vxp bench georef --data', args.data, '--artifacts', args.artifacts)}`"
         f" ({time.strftime('%Y-%m-%d')}, commit {commit or 'unknown'}; {machine()}). Model:"
         f" {command(args.artifacts)} (run {manifest['source']['run']!r}, model {manifest['model_hash'][:12]})."
         f" Dataset: {dataset.header.name}, {len(dataset.runs)} runs, {scans} scans. How the maps are built:"
         " vxp/bench/georef.py."),
        "",
        *table(["Mode", "Database", "R@1", "R@5", "R@1%", "Queries evaluated"],
               [[mode, kind, f"{ev.mean.recall_at[0]:.1f}", f"{ev.mean.recall_at[4]:.1f}",
                 f"{ev.mean.recall_at_1_percent:.1f}", ev.mean.num_evaluated] for (mode, kind), ev in results.items()]),
        "",
        *table(["Run", "Scans", "Points merged", "LAZ tiles", "LAZ MB"],
               [[run, s["scans"], f"{s['points']:,}", s["tiles"], f"{s['laz_mb']:.1f}"] for run, s in stats.items()]),
        "",
        ("Job time, upload to done, all runs (tile decoding, cutting and encoding; "
         f"{args.threads} encoder threads): " + ", ".join(f"{kind} {t:.0f} s" for kind, t in seconds.items())
         + f". Virtual LiDAR of the last kind: {lidar}."),
    ]
    return "\n".join(lines)
