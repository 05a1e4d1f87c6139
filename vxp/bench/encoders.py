"""`vxp bench encoders ARTIFACT_DIR`: CPU speed of the exported encoders, written to benchmarks/encoders.md.

Side by side in one run, median and p95 latency of one-sample calls after warm-up:
- image encoder: eager PyTorch fp32, eager bf16 autocast (only where bf16 matmul beats fp32 on this CPU), ONNX
  Runtime fp32 at two graph-optimisation levels and two thread counts, ONNX Runtime int8 dynamic quantisation
  (uint8 and int8 weights) and, for the artifact's network, static int8 (QDQ, calibrated on training images);
- cloud encoder: eager PyTorch vs the TorchScript module, on a 32-beam synthetic scan and a real 64-beam KITTI scan;
for the artifact's own (CPU preset) networks and for the paper-size ones (ViT-S/8 at 224, the full voxel stack,
random weights). Every variant's descriptor agreement with eager fp32 is its minimum cosine on real images; with
--recall, the change in 2D-3D and 3D-2D R@1 on the run's dataset is measured too (every image re-encoded).
The floor: this CPU's measured fp32 and bf16 matmul throughput, and what it implies for ViT-S/8's ~45 GFLOP.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import os
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from common import report
from export.artifacts import (
    CLOUD_FILE,
    IMAGE_FILE,
    IMAGE_INPUT,
    IMAGE_OUTPUT,
    CloudEncoder,
    ImageEncoder,
    cosine,
    export_image_encoder,
    onnx_session,
)
from export.variants import calibration_images, quantize_dynamic, quantize_static
from model.convert.kitti import camera2_calibration, object_lidar_to_camera2, parse_calib
from model.data.format import Calibration, PlaceDataset, load_cloud, read_dataset
from model.data.loading import ImageCache, cloud_tensor, resize_image
from model.data.subsample import evenly
from model.errors import VxpError
from model.eval.evaluate import run_descriptors
from model.eval.recall import RunSamples, evaluate_run_pairs
from model.nets.cloud_network import CloudNetwork
from model.nets.image_network import ImageNetwork, ImageNetworkConfig, build_image_network
from model.nets.loaders import GLOBAL_STAGE, checkpoint_path, load_cloud_network, load_image_network, run_dataset
from model.synth.town import generate, preset
from vxp.bench import machine

VIT_S8_GFLOP = 45.0  # per 224 x 224 image (the figure)
PAPER_IMAGE = "image, paper ViT-S/8 224"
TARGET_P50_MS, TARGET_SPEEDUP = 120.0, 2.0  # the targets for the paper-size image encoder on 2 cores


@dataclass
class Timing:
    name: str
    median_ms: float
    p95_ms: float
    agreement: float | None = None  # min cosine vs eager fp32
    note: str = ""


def latency(call: Callable[[], object], warmup: int, repeats: int) -> tuple[float, float]:
    """Median and p95 wall time (ms) of `repeats` calls after `warmup` calls."""
    for _ in range(warmup):
        call()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        call()
        times.append((time.perf_counter() - start) * 1e3)
    return float(np.median(times)), float(np.percentile(times, 95))


def matmul_gflops(dtype: torch.dtype, size: int = 1024, repeats: int = 10) -> float:
    """Measured dense matmul throughput: 2 n^3 FLOP per size x size product."""
    a, b = torch.randn(size, size).to(dtype), torch.randn(size, size).to(dtype)
    median_ms, _ = latency(lambda: torch.matmul(a, b), 2, repeats)
    return 2 * size**3 / (median_ms * 1e-3) / 1e9


ImageVariant = tuple[str, Callable[[np.ndarray], np.ndarray]]


def image_variants(encoder: ImageEncoder, onnx_path: Path, work: Path, threads: int, with_bf16: bool,
                   calibration: np.ndarray | None = None) -> list[ImageVariant]:
    """name -> a function uint8 N x H x W x 3 -> N x D descriptors. The first is the fp32 eager reference. With
    `calibration` images, the static int8 variant too."""

    def eager(x: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            return encoder(torch.from_numpy(x)).numpy()

    def eager_bf16(x: np.ndarray) -> np.ndarray:
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16):
            return encoder(torch.from_numpy(x)).float().numpy()

    # Weights stored in bf16 once, so autocast has no fp32 weight to cast on every call.
    encoder_bf16 = copy.deepcopy(encoder).to(torch.bfloat16) if with_bf16 else None

    def eager_bf16_weights(x: np.ndarray) -> np.ndarray:
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16):
            return encoder_bf16(torch.from_numpy(x)).float().numpy()

    def ort(path: Path, n_threads: int, level: str = "all") -> Callable[[np.ndarray], np.ndarray]:
        session = onnx_session(path, n_threads, level)
        return lambda x: session.run([IMAGE_OUTPUT], {IMAGE_INPUT: x})[0]

    variants: list[ImageVariant] = [("eager PyTorch fp32", eager)]
    if with_bf16:
        variants.append(("eager PyTorch bf16 autocast", eager_bf16))
        variants.append(("eager PyTorch bf16 autocast, bf16 weights", eager_bf16_weights))
    other = 2 if threads == 1 else 1
    variants += [
        (f"ORT fp32, basic graph opts, {threads} thread(s)", ort(onnx_path, threads, "basic")),
        (f"ORT fp32, all graph opts, {threads} thread(s)", ort(onnx_path, threads)),
        (f"ORT fp32, all graph opts, {other} thread(s)", ort(onnx_path, other)),
        (
            "ORT int8 dynamic MatMul/Gemm (uint8 weights)",
            ort(quantize_dynamic(onnx_path, work / "u8.onnx", "uint8"), threads),
        ),
        (
            "ORT int8 dynamic MatMul/Gemm (int8 weights)",
            ort(quantize_dynamic(onnx_path, work / "s8.onnx", "int8"), threads),
        ),
    ]
    if calibration is not None:
        static = quantize_static(onnx_path, work / "qdq.onnx", calibration)
        name = f"ORT int8 static QDQ, Conv included ({len(calibration)} training images)"
        variants.append((name, ort(static, threads)))
    return variants


def time_images(
    variants: list[ImageVariant], images: np.ndarray, warmup: int, repeats: int, progress: bool
) -> list[Timing]:
    reference = variants[0][1](images)
    rows = []
    for name, encode in tqdm(variants, desc="image variants", unit="variant", disable=not progress, leave=False):
        agreement = float(cosine(encode(images), reference).min())
        median_ms, p95_ms = latency(lambda encode=encode: encode(images[:1]), warmup, repeats)
        rows.append(Timing(name, median_ms, p95_ms, agreement))
    return rows


def time_clouds(
    eager: CloudNetwork, scripted: torch.jit.ScriptModule, scan: torch.Tensor, warmup: int, repeats: int
) -> list[Timing]:
    with torch.inference_mode():
        agreement = float(cosine(scripted(scan).numpy()[None], eager(scan).numpy()).min())
        rows = []
        calls = (("eager PyTorch", lambda: eager(scan), 1.0), ("TorchScript", lambda: scripted(scan), agreement))
        for name, call, agree in calls:
            median_ms, p95_ms = latency(call, warmup, repeats)
            rows.append(Timing(name, median_ms, p95_ms, agree))
    return rows


def recall_changes(
    run_dir: Path, dataset: PlaceDataset, variants: list[ImageVariant], width: int, height: int, progress: bool
) -> dict[str, tuple[float, float]]:
    """Per variant, (2D-3D R@1, 3D-2D R@1) with its image descriptors against the run's stage-3 cloud descriptors."""
    clouds = run_descriptors(run_dir, dataset, "cloud", progress)  # cached in RUN/eval like `vxp eval`'s
    runs = {run: RunSamples.from_dataset(dataset, run) for run in dataset.runs}
    images = {
        run: ImageCache(dataset, dataset.run_indices(run), width, height, progress=False).images
        for run in dataset.runs
    }
    out = {}
    for name, encode in tqdm(variants, desc="recall per variant", unit="variant", disable=not progress, leave=False):
        described = {
            run: np.concatenate([encode(x[i : i + 32]) for i in range(0, len(x), 32)]) for run, x in images.items()
        }
        r_2d3d = evaluate_run_pairs(described, clouds, runs, dataset.header.eval, progress=False).mean.recall_at[0]
        r_3d2d = evaluate_run_pairs(clouds, described, runs, dataset.header.eval, progress=False).mean.recall_at[0]
        out[name] = (float(r_2d3d), float(r_3d2d))
    return out


def kitti_scan_and_camera(kitti: Path) -> tuple[torch.Tensor, Calibration]:
    """Frame 000000 of a KITTI object-benchmark folder (calib/, velodyne/) and its left colour camera."""
    calib_path = kitti / "calib" / "000000.txt"
    scan_path = kitti / "velodyne" / "000000.bin"
    for path in (calib_path, scan_path):
        if not path.is_file():
            raise VxpError(
                f"bench encoders: {path} is missing; pass --kitti DIR, a KITTI object folder with calib/ and velodyne/"
            )
    raw = parse_calib(calib_path)
    calibration = camera2_calibration(raw, object_lidar_to_camera2(raw, calib_path), 1242, 375, calib_path)
    return torch.from_numpy(load_cloud(scan_path)), calibration


def synthetic_scan(work: Path) -> torch.Tensor:
    """A scan of the small town's 32-beam LiDAR (HDL-32E layout): the tiny town generated with that sensor."""
    config = dataclasses.replace(preset("tiny", 0), lidar=preset("small", 0).lidar)
    town = generate(config, work / "town-32-beam", progress=False)
    return cloud_tensor(read_dataset(town), 0)


def sample_images(dataset: PlaceDataset, count: int, width: int, height: int) -> np.ndarray:
    indices = evenly(len(dataset.samples), count)
    return ImageCache(dataset, indices, width, height, progress=False).images


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("artifacts", type=Path, help="an artifact folder written by `vxp export`")
    parser.add_argument("--run", type=Path, help="the training run it came from (default: manifest source.path)")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/encoders.md"), help="report to write")
    parser.add_argument("--kitti", type=Path, default=Path("tests/data/kitti_object"),
                        help="KITTI object-benchmark folder whose frame 000000 is the real 64-beam scan")
    parser.add_argument("--threads", type=int, default=2, help="torch and onnxruntime intra-op threads")
    parser.add_argument("--repeats", type=int, default=20, help="timed calls per variant, CPU-preset networks")
    parser.add_argument("--paper-repeats", type=int, default=5, help="timed calls per variant, paper-size networks")
    parser.add_argument("--warmup", type=int, default=2, help="untimed calls before timing")
    parser.add_argument("--agreement-images", type=int, default=8, help="real images for the cosine agreement")
    parser.add_argument("--recall", action="store_true", help="also measure the R@1 change of every image variant")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    progress = not args.quiet
    torch.set_num_threads(args.threads)
    manifest_path = args.artifacts / "manifest.json"
    if not manifest_path.is_file():
        raise VxpError(f"bench encoders: {manifest_path} is missing; pass a folder written by `vxp export`")
    manifest = json.loads(manifest_path.read_text())
    if args.run is None and "path" not in manifest.get("source", {}):
        raise VxpError("bench encoders: the manifest does not say which run it came from; pass --run RUN_DIR")
    run_dir = args.run if args.run is not None else Path(manifest["source"]["path"])
    dataset = read_dataset(run_dataset(run_dir))
    started, load = time.time(), os.getloadavg()[0]
    fp32, bf16 = matmul_gflops(torch.float32), matmul_gflops(torch.bfloat16)
    # bf16 is only worth timing where the CPU has bf16 matrix units (it is emulated, far slower, otherwise).
    with_bf16 = bf16 > fp32
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        kitti, kitti_camera = kitti_scan_and_camera(args.kitti)
        synthetic = synthetic_scan(work)
        scans = {
            f"synthetic 32-beam scan ({len(synthetic)} pts)": synthetic,
            f"KITTI 64-beam scan ({len(kitti)} pts)": kitti,
        }
        sections, recall, images = _cpu_preset_sections(args, run_dir, dataset, scans, work, with_bf16, progress)
        sections.update(_paper_sections(args, images, scans, kitti_camera, work, with_bf16, progress))
    line = report.command("vxp bench encoders", args.artifacts, "--threads", args.threads, "--repeats", args.repeats,
                          "--paper-repeats", args.paper_repeats, *(["--recall"] if args.recall else []))
    write_report(args.out, sections, recall, fp32, bf16, line, manifest, time.time() - started, load)
    print(f"wrote {args.out}")
    return 0


def _cpu_preset_sections(
    args: argparse.Namespace, run_dir: Path, dataset: PlaceDataset, scans: dict[str, torch.Tensor], work: Path,
    with_bf16: bool, progress: bool,
) -> tuple[dict[str, list[Timing]], dict[str, tuple[float, float]], np.ndarray]:
    """The artifact's own networks: eager from the run, exported from the folder. Also returns the real images."""
    image_net, image_cfg = load_image_network(run_dir)
    calibration = calibration_images(dataset, image_cfg.image_width, image_cfg.image_height)
    variants = image_variants(
        ImageEncoder(image_net).eval(), args.artifacts / IMAGE_FILE, work, args.threads, with_bf16, calibration
    )
    images = sample_images(dataset, args.agreement_images, image_cfg.image_width, image_cfg.image_height)
    sections = {"image, CPU preset": time_images(variants, images, args.warmup, args.repeats, progress)}
    recall = (
        recall_changes(run_dir, dataset, variants, image_cfg.image_width, image_cfg.image_height, progress)
        if args.recall
        else {}
    )
    cloud_net = load_cloud_network(checkpoint_path(run_dir, GLOBAL_STAGE))
    scripted = torch.jit.load(str(args.artifacts / CLOUD_FILE)).eval()
    for name, scan in scans.items():
        sections[f"cloud, CPU preset, {name}"] = time_clouds(cloud_net, scripted, scan, args.warmup, args.repeats)
    return sections, recall, images


def _paper_sections(
    args: argparse.Namespace, images: np.ndarray, scans: dict[str, torch.Tensor], camera: Calibration, work: Path,
    with_bf16: bool, progress: bool,
) -> dict[str, list[Timing]]:
    """Paper size, random weights: ViT-S/8 at 224 and the full voxel stack with KITTI's camera."""
    torch.manual_seed(0)
    cfg = ImageNetworkConfig()  # the paper's: DINO ViT-S/8 at 224 x 224
    net: ImageNetwork = build_image_network(cfg).eval()
    export_image_encoder(net, cfg.image_height, cfg.image_width, work / "paper.onnx")
    variants = image_variants(ImageEncoder(net).eval(), work / "paper.onnx", work, args.threads, with_bf16)
    resized = np.stack([resize_image(x, cfg.image_width, cfg.image_height) for x in images[:2]])
    sections = {PAPER_IMAGE: time_images(variants, resized, 1, args.paper_repeats, progress)}
    cloud = CloudNetwork(camera).eval()
    scripted = torch.jit.script(CloudEncoder(cloud).eval())
    for name, scan in scans.items():
        sections[f"cloud, paper voxel stack, {name}"] = time_clouds(cloud, scripted, scan, 1, args.paper_repeats)
    return sections


def write_report(
    path: Path, sections: dict[str, list[Timing]], recall: dict[str, tuple[float, float]], fp32: float, bf16: float,
    command: str, manifest: dict, seconds: float, load: float,
) -> None:
    lines = [
        "# Encoder speed on this CPU",
        "",
        f"Command: `{command}` ({seconds:.0f} s).",
        f"Machine: {machine()}; 1-minute load average {load:.1f} when the run started (the cores are shared).",
        (
            f"Artifact: run `{manifest['source']['run']}`, model_hash `{manifest['model_hash'][:16]}`,"
            f" image {manifest['image_encoder']['width']} x {manifest['image_encoder']['height']}."
        ),
        (
            "Latency of one-sample calls (batch 1) after warm-up; agreement = minimum cosine vs eager fp32 on real"
            " images of the run's dataset (resized for the paper-size network);"
            " paper-size networks have random weights."
        ),
        "",
        "## Floor: measured matmul throughput (1024 x 1024 x 1024, torch.matmul)",
        "",
        f"fp32: {fp32:.1f} GFLOP/s; bf16: {bf16:.1f} GFLOP/s. ViT-S/8 at 224 is ~{VIT_S8_GFLOP:.0f} GFLOP per image,"
        f" so fp32 needs at least {VIT_S8_GFLOP / fp32 * 1e3:.0f} ms"
        f" and bf16 {VIT_S8_GFLOP / bf16 * 1e3:.0f} ms per image at these rates."
        + (
            ""
            if bf16 > fp32
            else " bf16 is slower than fp32 here (no bf16 matrix units), so the bf16 variants are not timed."
        ),
    ]
    for title, rows in sections.items():
        base = rows[0].median_ms
        lines += ["", f"## {title}", "",
                  *report.table(["variant", "p50 ms", "p95 ms", "speed-up vs first row", "agreement (min cosine)"],
                                [[row.name, f"{row.median_ms:.1f}", f"{row.p95_ms:.1f}", f"{base / row.median_ms:.2f}x",
                                  "-" if row.agreement is None else f"{row.agreement:.6f}"] for row in rows])]
    if PAPER_IMAGE in sections:
        lines += ["", "## Against the targets (paper-size image encoder)", "", _verdict(sections[PAPER_IMAGE], fp32)]
    lines += ["", "## R@1 change (CPU preset network, run's dataset)", ""]
    if recall:
        ref = next(iter(recall.values()))
        lines += report.table(["variant", "2D-3D R@1", "change", "3D-2D R@1", "change"],
                              [[name, f"{a:.1f}", f"{a - ref[0]:+.1f}", f"{b:.1f}", f"{b - ref[1]:+.1f}"]
                               for name, (a, b) in recall.items()])
    else:
        lines.append("Not measured in this run (pass --recall with a trained run of the synthetic benchmark).")
    report.write_report(path, lines)


def _verdict(rows: list[Timing], fp32: float) -> str:
    """The fastest variant against the issue's p50 and speed-up targets, and the fp32 matmul floor."""
    best = min(rows[1:], key=lambda r: r.median_ms)
    speedup = rows[0].median_ms / best.median_ms
    met = best.median_ms <= TARGET_P50_MS and speedup >= TARGET_SPEEDUP
    return (
        f"Fastest: {best.name}, p50 {best.median_ms:.0f} ms, {speedup:.2f}x eager fp32"
        f" (agreement {best.agreement:.6f})."
        f" Target p50 <= {TARGET_P50_MS:.0f} ms and >= {TARGET_SPEEDUP:.0f}x: {'met' if met else 'not met'}."
        f" At the measured fp32 matmul rate, {VIT_S8_GFLOP:.0f} GFLOP take {VIT_S8_GFLOP / fp32 * 1e3:.0f} ms;"
        f" the target needs {VIT_S8_GFLOP / TARGET_P50_MS * 1e3:.0f} GFLOP/s."
    )
