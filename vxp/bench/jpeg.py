"""`vxp bench jpeg`: does the service's JPEG draft decode (service/formats.py, VXP_JPEG_DRAFT) change retrieval?

A place dataset's camera images are saved as JPEG (quality 90) at each --sizes (the photo a user would upload,
larger than the training camera's), then turned into descriptors through the service's own path: decode (whole, or
at libjpeg's DCT scale that still fills the encoder's input), fit to the encoder's input, the artifacts' ONNX
encoder. The database is the artifacts' cloud descriptors of the same dataset; 2D-3D recall over every sample of
the dataset (a town held out of training: --queries all), whole decode against draft decode, written to
benchmarks/jpeg.md.
"""

from __future__ import annotations

import argparse
import io
import time
from pathlib import Path

import numpy as np
from PIL import Image
from tqdm import tqdm

from common.report import command, table, write_report
from export.artifacts import cosine
from model.data.format import read_dataset
from model.eval.artifacts import artifact_descriptors
from model.eval.recall import RunSamples, evaluate_run_pairs, one_percent_k
from service.encoders import Encoders
from service.formats import Limits, decode
from service.retrieval import image_fit
from vxp.bench import machine
from vxp.bench.load import image_size


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("artifacts", type=Path, help="artifact folder (`vxp export`)")
    parser.add_argument("--dataset", type=Path, required=True, help="place dataset whose images and scans are used")
    parser.add_argument("--sizes", nargs="+", type=image_size, default=[(640, 480), (1280, 960)], metavar="WxH",
                        help="sizes of the JPEG photos (default 640x480 1280x960: decoded at 1/2 and 1/4)")
    parser.add_argument("--queries", choices=["all", "test-regions"], default="all",
                        help="which samples are queries (all: a town held out of training)")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/jpeg.md"), help="report")


def service_descriptors(encoders, jpegs: list[bytes], draft: bool) -> tuple[np.ndarray, list[float]]:
    """Descriptors of JPEG uploads through the service's decode, fit and encoder; the decode scales used."""
    limits = Limits(max_points=1, max_image_pixels=200_000_000)
    fit = image_fit(encoders.manifest, {})
    rows, scales = [], []
    for data in jpegs:
        decoded = decode(data, limits, "photo.jpg", "auto", fit.decode_size if draft else None)
        rows.append(encoders.encode_image(fit.fit(decoded))[0])
        scales.append(decoded.scale)
    return np.stack(rows), scales


def run(args: argparse.Namespace) -> int:
    dataset = read_dataset(args.dataset)
    encoders = Encoders(args.artifacts, threads=2)
    clouds = artifact_descriptors(args.artifacts, dataset, "cloud")
    runs = {run: RunSamples.from_dataset(dataset, run, args.queries) for run in dataset.runs}
    rows = []
    for width, height in args.sizes:
        images = {}
        for run in tqdm(dataset.runs, desc=f"{width}x{height} JPEG", unit="run"):
            jpegs = []
            for i in dataset.run_indices(run):
                out = io.BytesIO()
                Image.open(dataset.samples[i].image).convert("RGB").resize((width, height), Image.Resampling.BICUBIC
                                                                          ).save(out, "JPEG", quality=90)
                jpegs.append(out.getvalue())
            images[run] = jpegs
        result, descriptors = {}, {}
        for draft in (False, True):
            descriptors[draft], scales = {}, []
            for run, jpegs in images.items():
                descriptors[draft][run], run_scales = service_descriptors(encoders, jpegs, draft)
                scales += run_scales
            evaluation = evaluate_run_pairs(descriptors[draft], clouds, runs, dataset.header.eval, progress=False,
                                            pairs=dataset.header.eval_pairs)
            result[draft] = (evaluation.mean, sorted(set(scales)))
        lowest = min(float(cosine(descriptors[True][run], descriptors[False][run]).min()) for run in dataset.runs)
        rows.append(((width, height), result, lowest))
    database = min(len(d) for d in clouds.values())
    table_rows = []
    for (width, height), result, lowest in rows:
        whole_mean, draft_mean = result[False][0], result[True][0]
        scales = ", ".join(f"1/{round(1 / s)}" if s < 1 else "1" for s in result[True][1])
        change = draft_mean.recall_at[0] - whole_mean.recall_at[0]  # recalls in percent
        table_rows.append([f"{width} x {height}", scales, f"{whole_mean.recall_at[0]:.1f}",
                           f"{draft_mean.recall_at[0]:.1f}", f"{change:+.1f}", f"{whole_mean.recall_at_1_percent:.1f}",
                           f"{draft_mean.recall_at_1_percent:.1f}", f"{lowest:.4f}"])
    sizes = " ".join(f"{w}x{h}" for w, h in args.sizes)
    line = command("vxp bench jpeg", args.artifacts, "--dataset", args.dataset, "--sizes", sizes,
                   "--queries", args.queries)
    lines = ["# JPEG draft decode: retrieval through the service's decode, whole against draft", "",
             f"Command: `{line}`",
             f"Date: {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; machine: {machine()}.",
             (f"Dataset: {dataset.header.name} ({len(dataset)} samples, {len(dataset.runs)} runs); 2D-3D: image queries"
              f" (JPEG quality 90 at each size, through the service's decode, fit and ONNX encoder) against the"
              f" artifacts' cloud descriptors; R@1% = R@{one_percent_k(database)}. Mean over the dataset's run pairs."),
             "", *table(["JPEG size", "decode scale (draft)", "whole R@1", "draft R@1", "change", "whole R@1%",
                         "draft R@1%", "lowest cosine, draft vs whole"], table_rows, align="llrrrrrr")]
    print(write_report(args.out, lines))
    return 0
