"""`vxp export`: a trained run -> the self-contained artifact folder the service loads (docs/artifacts.md).

    image_encoder.onnx, cloud_encoder.pt   the encoders (export/artifacts.py), once parity holds
    image_encoder.NAME.onnx                a faster form of the image encoder, only where it passes the bar
                                           (export/variants.py)
    manifest.json                          the method, sizes, range, baked camera, source hashes, the parity
                                           figures measured here and every variant's figures and verdict
The folder is built in a temporary sibling and renamed into place only once parity holds, so a failed export
never leaves a folder the service could load.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import tempfile
from pathlib import Path

import torch

from common.host import CORES
from common.manifest import Camera, CloudEncoder, ImageEncoder, ImageVariant, Manifest, write_manifest
from export.artifacts import (
    CLOUD_FILE,
    IMAGE_FILE,
    IMAGE_INPUT,
    IMAGE_OUTPUT,
    Parity,
    check_parity,
    export_cloud_encoder,
    export_image_encoder,
    parity_samples,
    sha256_of,
)
from export.variants import (
    CANDIDATES,
    MAX_RECALL_CHANGE,
    MIN_SPEEDUP,
    SAMPLES_PER_RUN,
    Timer,
    check_variants,
    variants_entry,
)
from model.data.format import Calibration, read_dataset
from model.errors import VxpError
from model.eval.evaluate import run_descriptors
from model.nets.cloud_network import CloudNetworkConfig
from model.nets.image_network import ImageNetworkConfig
from model.nets.liploc_network import RangeImageNetworkConfig
from model.nets.loaders import (
    CONFIG_NAME,
    GLOBAL_STAGE,
    IMAGE_STAGE,
    CloudNetworkConfigs,
    checkpoint_path,
    cloud_network_name,
    load_cloud_checkpoint,
    load_image_network,
    run_dataset,
)


def cloud_encoder_entry(cloud_cfg: CloudNetworkConfigs) -> CloudEncoder:
    """The manifest's cloud_encoder: the file and the preprocessing baked into it. `point_cloud_range` is the box
    outside which no point reaches the network (the service refuses a cloud with no point inside it)."""
    if isinstance(cloud_cfg, RangeImageNetworkConfig):
        reach = cloud_cfg.range_image.max_range_m
        return CloudEncoder(CLOUD_FILE, (-reach, -reach, -reach, reach, reach, reach),
                            {"range_image": dataclasses.asdict(cloud_cfg.range_image)})
    voxel = cloud_cfg.voxel
    preprocessing: dict[str, object] = {"voxel_size": list(voxel.voxel_size), "max_points_per_voxel": voxel.max_points,
                                        "max_voxels": voxel.max_voxels}
    if isinstance(cloud_cfg, CloudNetworkConfig):
        preprocessing["projection"] = cloud_cfg.projection
    return CloudEncoder(CLOUD_FILE, (*voxel.range_min, *voxel.range_max), preprocessing)


def build_manifest(
    run_dir: Path, cloud_cfg: CloudNetworkConfigs, image_cfg: ImageNetworkConfig, calibration: Calibration,
    folder: Path, parity: Parity, variants: dict[str, object], variant_checks: dict[str, object] | None,
) -> Manifest:
    image = ImageEncoder(IMAGE_FILE, IMAGE_INPUT, IMAGE_OUTPUT, image_cfg.image_width, image_cfg.image_height,
                         {name: ImageVariant.from_json(entry, f"image_encoder.variants.{name}")
                          for name, entry in variants.items()})
    return Manifest(
        method=cloud_network_name(cloud_cfg),
        descriptor_dim=image_cfg.descriptor_dim,
        normalized=image_cfg.normalize,
        image_encoder=image,
        cloud_encoder=cloud_encoder_entry(cloud_cfg),
        camera=Camera(**dataclasses.asdict(calibration)),
        model_hash=sha256_of(folder / IMAGE_FILE, folder / CLOUD_FILE),
        source={
            "run": Path(run_dir).resolve().name,
            "path": str(Path(run_dir).resolve()),
            "config_sha256": sha256_of(Path(run_dir) / CONFIG_NAME),
            # the two checkpoints the encoders come from, image then cloud, hashed in that order
            "checkpoint_sha256": sha256_of(*checkpoints(run_dir)),
        },
        parity=parity.figures(),
        variant_checks=variant_checks,
    )


def checkpoints(run_dir: Path) -> tuple[Path, Path]:
    return checkpoint_path(run_dir, IMAGE_STAGE), checkpoint_path(run_dir, GLOBAL_STAGE)


def export_run(
    run_dir: Path, out: Path, samples: int = 16, overwrite: bool = False, progress: bool = True,
    device: torch.device | str = "cpu", variants: tuple[str, ...] = CANDIDATES, min_speedup: float = MIN_SPEEDUP,
    max_recall_change: float = MAX_RECALL_CHANGE, threads: int = CORES, samples_per_run: int = SAMPLES_PER_RUN,
    timer: Timer | None = None,
) -> dict[str, object]:
    """Write the artifact folder of a trained run to `out` once parity holds; returns the manifest. The encoders are
    exported from the CPU, so the artifacts load on a CPU; `device` runs the eager side of the parity check (and
    encodes the dataset's clouds for the variants' recall). Each of `variants` is shipped where it is at least
    `min_speedup` times faster than fp32 on `threads` intra-op threads and changes no R@1 (on at most
    `samples_per_run` samples of each run) by more than `max_recall_change` points (export/variants.py); `timer`
    measures the encoders' latencies (default: timing them here, export/variants.py's median_latencies)."""
    run_dir, out = Path(run_dir), Path(out)
    if out.exists() and not overwrite:
        raise VxpError(f"{out} already exists; remove it or pass --force to replace it")
    unknown = [name for name in variants if name not in CANDIDATES]
    if unknown:
        raise VxpError(f"unknown image encoder variant {', '.join(unknown)}; choose from {', '.join(CANDIDATES)}")
    dataset_path = run_dataset(run_dir)
    for path in checkpoints(run_dir):
        if not path.is_file():
            raise VxpError(f"{path} is missing; train every stage of the run first (`vxp train all`)")
    dataset = read_dataset(dataset_path)
    indices = parity_samples(dataset, samples)
    image_net, image_cfg = load_image_network(run_dir)
    cloud_net, cloud_cfg, calibration = load_cloud_checkpoint(checkpoints(run_dir)[1])

    out.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    os.chmod(staging, 0o755)  # mkdtemp makes it private; the service may run as another user
    try:
        export_image_encoder(image_net, image_cfg.image_height, image_cfg.image_width, staging / IMAGE_FILE)
        export_cloud_encoder(cloud_net, staging / CLOUD_FILE)
        parity = check_parity(image_net, image_cfg, cloud_net, staging, dataset, indices, progress, device)
        failures = parity.failures()
        if failures:
            shown = "; ".join(failures[:5]) + (f"; and {len(failures) - 5} more" if len(failures) > 5 else "")
            raise VxpError(f"parity failed, nothing written to {out}: {shown}")
        shipped, checks = {}, None
        if variants:
            clouds = run_descriptors(run_dir, dataset, "cloud", progress, device)
            tried, queries = check_variants(staging, list(variants), dataset, image_cfg.image_width,
                                            image_cfg.image_height, clouds, threads, samples_per_run, timer=timer,
                                            progress=progress)
            shipped, checks = variants_entry(staging, tried, queries, min_speedup, max_recall_change, threads,
                                             samples_per_run)
        manifest = write_manifest(staging, build_manifest(run_dir, cloud_cfg, image_cfg, calibration, staging,
                                                          parity, shipped, checks))
        _move_into_place(staging, out)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return manifest


def _move_into_place(staging: Path, out: Path) -> None:
    """Rename the finished folder to `out` (a directory cannot be renamed over a non-empty one: move it aside)."""
    old = None
    if out.exists():
        old = out.with_name(f".{out.name}.old-{os.getpid()}")
        os.replace(out, old)
    os.replace(staging, out)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
