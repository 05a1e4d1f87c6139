"""`vxp serve [--demo]`: the retrieval service (service/cli.py), plus a demo that needs nothing but this repository.

--demo serves the small artifact folder committed in demo/artifacts (trained by this project on its synthetic
town; demo/README.md has the commands that made it) and, on the first start, a map built from one synthetic run:
the day run's LiDAR scans of a `small` town the artifacts never trained on (seed DEMO_TOWN_SEED: what a newcomer
sees is what a user querying new streets gets), generated into .demo/ and bulk-loaded through the service's own
seed-archive path. It then prints a curl command that queries
that map with a camera image from the night run (2D-3D across conditions).

It sits above both packages because it generates the town (model) and serves it (service); the service itself never
imports `model`.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import tarfile
from pathlib import Path
from typing import TYPE_CHECKING

from common.fsio import add_tar_member
from model.errors import VxpError
from service import cli as service_cli
from service.errors import ConfigError
from service.settings import Settings

if TYPE_CHECKING:  # model.data needs the training dependencies, which plain `vxp serve` must not import
    from model.data.format import Sample

REPOSITORY = Path(__file__).resolve().parents[1]
DEMO_ARTIFACTS = REPOSITORY / "demo" / "artifacts"
DEMO_CACHE = REPOSITORY / ".demo"
MAP_RUN, QUERY_RUN = "run00", "run01"  # the small town's first two runs: day and night
DEMO_TOWN_SEED = 7  # not a training town of demo/artifacts (demo/README.md lists those)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    service_cli.add_arguments(parser)
    parser.add_argument("--demo", action="store_true",
                        help="serve demo/artifacts with a map of a synthetic run"
                             " (generated on first start into .demo/)")


def _seed_archive(town: Path, archive: Path) -> None:
    """The map run's scans as a bulk archive (places.csv + .bin files), written atomically."""
    from model.data.format import read_dataset

    ds = read_dataset(town)
    rows = io.StringIO()
    writer = csv.writer(rows, lineterminator="\n")
    writer.writerow(["file", "northing", "easting", "height", "yaw", "timestamp", "tags"])
    tmp = archive.with_suffix(".tmp")
    with tarfile.open(tmp, "w") as tar:
        for i in ds.run_indices(MAP_RUN):
            s = ds.samples[i]
            name = f"clouds/{s.cloud.name}"
            tar.add(s.cloud, arcname=name)
            tags = json.dumps({"run": s.run, "condition": s.condition})
            writer.writerow([name, s.northing, s.easting, s.height, s.yaw, s.timestamp_us * 1e-6, tags])
        add_tar_member(tar, "places.csv", rows.getvalue().encode())
    tmp.replace(archive)


def demo_store(artifacts: Path) -> Path:
    """The demo's store folder for a model: one per model, since a map filled by an earlier demo model would
    answer the queries of a new one with 409 (descriptors of different models are not comparable)."""
    manifest = artifacts / "manifest.json"  # a missing or bad one is reported by `serve`
    try:
        model = str(json.loads(manifest.read_text())["model_hash"])[:12]
    except (OSError, ValueError, KeyError, TypeError):
        model = "unknown"
    return DEMO_CACHE / f"store-{model}-town{DEMO_TOWN_SEED}"  # a new model or demo town: a new map


def prepare_demo() -> tuple[Path, Sample]:
    """Generate the demo's runs and seed archive (first start only); returns the archive and a night sample whose
    image to query with."""
    from model.data.format import HEADER_NAME, read_dataset
    from model.synth.town import generate, preset

    if not (DEMO_ARTIFACTS / "manifest.json").is_file():
        raise VxpError(f"{DEMO_ARTIFACTS}: the demo artifact folder is missing (demo/README.md says how to make it)")
    town = DEMO_CACHE / f"town-seed{DEMO_TOWN_SEED}"
    if not (town / HEADER_NAME).is_file():
        print(f"vxp serve --demo: generating the demo's synthetic runs into {town} (first start only)")
        generate(preset("small", DEMO_TOWN_SEED, runs=2), town, progress=True)
    archive = DEMO_CACHE / f"map-seed{DEMO_TOWN_SEED}.tar"
    if not archive.is_file():
        _seed_archive(town, archive)
    ds = read_dataset(town)
    return archive, ds.samples[int(ds.run_indices(QUERY_RUN)[40])]


def demo_settings(args: argparse.Namespace, archive: Path) -> Settings:
    """The service settings of the demo: the VXP_* environment variables, with demo/artifacts, a store for its model
    and the map 'demo' filled from `archive` in their place (--artifacts and --store still choose those folders)."""
    artifacts = args.artifacts or DEMO_ARTIFACTS
    return service_cli.build_settings({"artifacts": artifacts, "store": args.store or demo_store(artifacts),
                                       "seed_archive": archive, "seed_map": "demo", "seed_modality": "cloud"})


def run(args: argparse.Namespace) -> int:
    if not args.demo:
        return service_cli.run(args)
    try:  # a port in use is told before the demo town is generated (minutes on the first start)
        listener = None if args.openapi is not None else service_cli.listen(args.host, args.port)
    except ConfigError as err:
        return service_cli.fail(str(err))
    archive, query = prepare_demo()
    url = f"http://{args.host}:{args.port}"
    print(
        "vxp serve --demo: the map 'demo' fills with the day run's LiDAR scans in the background "
        f"(progress: curl {url}/v1/maps/demo). Then ask where a night camera image was taken:\n"
        f"  curl -s -F file=@{query.image} -F k=3 {url}/v1/maps/demo/query\n"
        f"It was taken at northing {query.northing:.1f}, easting {query.easting:.1f}."
    )
    if args.openapi is not None:  # the spec needs no settings
        return service_cli.write_openapi(args.openapi)
    try:
        settings = demo_settings(args, archive)
    except ConfigError as err:
        return service_cli.fail(str(err))
    return service_cli.serve(settings, args, listener)
