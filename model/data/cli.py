"""`vxp show DATASET`: validate a place dataset and print what it holds."""

from __future__ import annotations

import argparse
from collections import Counter

from model.data.format import read_dataset
from model.data.geometry import train_test_split


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dataset", help="place-dataset folder (holds dataset.yaml)")


def run(args: argparse.Namespace) -> int:
    ds = read_dataset(args.dataset)
    h = ds.header
    c = h.calibration
    print(f"{h.name}: {len(ds)} samples in {len(ds.runs)} runs, image {c.image_width}x{c.image_height}")
    for run in ds.runs:
        idx = ds.run_indices(run)
        train, test = train_test_split(ds, [run])
        conditions = Counter(ds.samples[i].condition or "-" for i in idx)
        cond = ", ".join(f"{k} {v}" for k, v in sorted(conditions.items()))
        print(f"  {run}: {len(idx)} samples ({len(train)} train, {len(test)} in test regions); conditions: {cond}")
    print(f"  test regions: {', '.join(r.name for r in h.test_regions) or 'none'}")
    print(f"  train thresholds: {h.train}")
    print(f"  eval thresholds: {h.eval}")
    return 0
