"""`vxp export RUN_DIR --out ARTIFACT_DIR`: write the artifact folder the service loads (export/artifacts.py)."""

from __future__ import annotations

import argparse
from pathlib import Path

from export.artifacts import MIN_COSINE
from model.device import DEVICE_HELP, resolve_device


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run", type=Path, help="a trained run folder (every stage of its method finished)")
    parser.add_argument("--out", type=Path, required=True, help="artifact folder to write")
    parser.add_argument("--samples", type=int, default=16, help="dataset samples checked for parity (default 16)")
    parser.add_argument("--force", action="store_true", help="replace an existing artifact folder")
    parser.add_argument("--device", default="auto", help=f"where the eager side of the parity check runs: {DEVICE_HELP};"
                        " the artifacts are exported from the CPU and load on one")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    from export.artifacts import export_run

    device = resolve_device(args.device)
    manifest = export_run(args.run, args.out, args.samples, overwrite=args.force, progress=not args.quiet, device=device)
    parity = manifest["parity"]
    print(
        f"wrote {args.out}: parity on {parity['samples']} samples, image min cosine {parity['image_min_cosine']:.6f},"
        f" cloud min cosine {parity['cloud_min_cosine']:.6f} (>= {MIN_COSINE}), {parity['rankings']};"
        f" model_hash {manifest['model_hash'][:16]}"
    )
    return 0
