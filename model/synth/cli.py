"""`vxp synth OUT --preset tiny|small|full --seed N`: generate the synthetic town place dataset."""

from __future__ import annotations

import argparse
import shutil
import time
from dataclasses import replace
from pathlib import Path

from model.data.format import HEADER_NAME
from model.errors import VxpError
from model.synth.lidar import VERTICAL_FOV_DEG
from model.synth.town import PRESETS, SynthConfig, generate, preset


def _image_size(text: str) -> tuple[int, int]:
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, e.g. 320x240, got {text!r}") from None
    if width < 16 or height < 16:
        raise argparse.ArgumentTypeError(f"image size must be at least 16x16, got {text!r}")
    return width, height


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("out", type=Path, help="output dataset folder")
    parser.add_argument(
        "--preset", choices=sorted(PRESETS), default="small", help="town size, runs and sensors (default: small)"
    )
    parser.add_argument("--seed", type=int, default=0, help="same seed, same bytes (default: 0)")
    parser.add_argument(
        "--image-size", type=_image_size, help="camera image WIDTHxHEIGHT (default: the preset's, 320x240)"
    )
    parser.add_argument(
        "--beams", type=int, choices=sorted(VERTICAL_FOV_DEG), help="LiDAR beams (default: the preset's, 32)"
    )
    parser.add_argument("--azimuth-steps", type=int, help="LiDAR firings per revolution (default: the preset's, 1024)")
    parser.add_argument(
        "--scan-offset",
        type=float,
        help="max distance in metres along the route between a sample's image and its scan (default: 5)",
    )
    parser.add_argument(
        "--gps-noise",
        type=float,
        help="GPS noise in metres: bias amplitude, white noise of half this sigma (default: 1)",
    )
    parser.add_argument("--runs", type=int, help="number of runs (traversals)")
    parser.add_argument("--samples-per-run", type=int, help="samples per run, one every 5 m")
    parser.add_argument(
        "--force", action="store_true", help="replace the dataset OUT already holds (its runs/ folder is deleted)"
    )


def config_from_args(args: argparse.Namespace) -> SynthConfig:
    config = preset(args.preset, args.seed)
    checks = (
        ("--runs", args.runs, 1),
        ("--samples-per-run", args.samples_per_run, 1),
        ("--azimuth-steps", args.azimuth_steps, 8),
    )
    for flag, value, least in checks:
        if value is not None and value < least:
            raise VxpError(f"{flag} must be at least {least}, got {value}")
    for flag, value in (("--scan-offset", args.scan_offset), ("--gps-noise", args.gps_noise)):
        if value is not None and not value >= 0:
            raise VxpError(f"{flag} must be a non-negative number of metres, got {value}")
    if args.image_size is not None:
        config = replace(config, camera=replace(config.camera, width=args.image_size[0], height=args.image_size[1]))
    lidar = {k: v for k, v in (("beams", args.beams), ("azimuth_steps", args.azimuth_steps)) if v is not None}
    if lidar:
        config = replace(config, lidar=replace(config.lidar, **lidar))
    fields = {
        "runs": args.runs,
        "samples_per_run": args.samples_per_run,
        "scan_offset_m": args.scan_offset,
        "gps_noise_m": args.gps_noise,
    }
    return replace(config, **{k: v for k, v in fields.items() if v is not None})


def run(args: argparse.Namespace) -> int:
    config = config_from_args(args)
    if (args.out / HEADER_NAME).exists() and not args.force:
        raise VxpError(f"{args.out} already holds a dataset ({HEADER_NAME}); pass --force to overwrite it")
    if args.out.exists() and not args.out.is_dir():
        raise VxpError(f"{args.out} exists and is not a folder")
    if (args.out / HEADER_NAME).exists():
        shutil.rmtree(args.out / "runs", ignore_errors=True)  # no stale files of the earlier dataset
    start = time.perf_counter()
    out = generate(config, args.out)
    print(
        f"wrote {config.runs} runs x {config.samples_per_run} samples to {out} in {time.perf_counter() - start:.1f} s; "
        f"contact sheet: {out / 'contact_sheet.png'}"
    )
    return 0
