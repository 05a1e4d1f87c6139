"""`vxp export RUN_DIR --out ARTIFACT_DIR`: write the artifact folder the service loads (export/folder.py)."""

from __future__ import annotations

import argparse
from pathlib import Path

from common.host import CORES
from export.artifacts import MIN_COSINE
from export.folder import export_run
from export.variants import CANDIDATES, MAX_RECALL_CHANGE, MIN_SPEEDUP, SAMPLES_PER_RUN
from model.device import DEVICE_HELP, resolve_device
from model.errors import VxpError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run", type=Path, help="a trained run folder (every stage of its method finished)")
    parser.add_argument("--out", type=Path, required=True, help="artifact folder to write")
    parser.add_argument("--samples", type=int, default=16, help="dataset samples checked for parity (default 16)")
    parser.add_argument("--force", action="store_true", help="replace an existing artifact folder")
    parser.add_argument("--device", default="auto",
                        help=f"where the eager side of the parity check runs: {DEVICE_HELP};"
                        " the artifacts are exported from the CPU and load on one")
    parser.add_argument("--variants", nargs="+", default=list(CANDIDATES), choices=[*CANDIDATES, "none"],
                        help="faster image encoders to try; each is shipped only where it passes the bar below"
                        f" (default: {' '.join(CANDIDATES)}; none: fp32 only)")
    parser.add_argument("--min-speedup", type=float, default=MIN_SPEEDUP,
                        help=f"a variant ships at this many times fp32's speed or more (default {MIN_SPEEDUP})")
    parser.add_argument("--max-recall-change", type=float, default=MAX_RECALL_CHANGE,
                        help="and changes no R@1 (2D-3D, 3D-2D, 2D-2D, the run's dataset) by more points"
                        f" (default {MAX_RECALL_CHANGE})")
    parser.add_argument("--variant-samples", type=int, default=SAMPLES_PER_RUN, metavar="N",
                        help="R@1 of the variants is scored on at most N samples of each run, spread along it"
                        f" (default {SAMPLES_PER_RUN}; each candidate describes each of them once)")
    parser.add_argument("--threads", type=int, default=CORES,
                        help="intra-op threads the variants are timed with, as the service runs them"
                        f" (default {CORES})")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    if "none" in args.variants and len(args.variants) > 1:
        raise VxpError("--variants none cannot be combined with variant names")
    if args.threads < 1:
        raise VxpError(f"--threads must be at least 1, got {args.threads}")
    if args.variant_samples < 2:
        raise VxpError(f"--variant-samples must be at least 2, got {args.variant_samples}")
    device = resolve_device(args.device)
    variants = () if args.variants == ["none"] else tuple(dict.fromkeys(args.variants))
    manifest = export_run(args.run, args.out, args.samples, overwrite=args.force, progress=not args.quiet,
                          device=device, variants=variants, min_speedup=args.min_speedup,
                          max_recall_change=args.max_recall_change, threads=args.threads,
                          samples_per_run=args.variant_samples)
    parity = manifest["parity"]
    print(
        f"wrote {args.out}: parity on {parity['samples']} samples, image min cosine {parity['image_min_cosine']:.6f},"
        f" cloud min cosine {parity['cloud_min_cosine']:.6f} (>= {MIN_COSINE}), {parity['rankings']};"
        f" model_hash {manifest['model_hash'][:16]}"
    )
    checks = manifest.get("variant_checks")
    for name, figures in (checks["candidates"].items() if checks else ()):
        verdict = "shipped" if figures["shipped"] else f"not shipped: {figures['refused']}"
        print(f"image encoder {name}: {figures['speedup']:.2f}x fp32"
              f" ({figures['ms']:.1f} against {figures['fp32_ms']:.1f} ms,"
              f" {checks['threads']} threads), R@1 change {figures['recall_change']:.2f} points"
              f" ({min(checks['queries'].values())} queries or more), min cosine {figures['min_cosine']:.4f}:"
              f" {verdict}")
    return 0
