"""`vxp merge DATASET... --out DIR`: several place datasets (towns, cities, seasons of a fleet) as one, to train on
all of them.

Input k's runs become `<prefix>_<run>` (the prefix is the dataset folder's name, or k where names repeat) and its
positions and test regions move by k x SPACING_M in easting, so places of different inputs are never within a
positive, negative or region distance of each other: the samplers and evaluation, which compare positions only
over tens of metres, see each input's streets alone, and an ordered pair of runs from different inputs has no
positives (it drops out of evaluation's mean). The inputs must share the calibration and the thresholds: one
dataset has one camera model and one protocol. The folder holds only the header and the runs' CSVs; images and
clouds stay in the inputs' folders, referenced by relative paths.
"""

from __future__ import annotations

import argparse
import dataclasses
import shutil
from collections.abc import Sequence
from pathlib import Path

from model.data.format import HEADER_NAME, Header, PlaceDataset, Region, read_dataset, write_dataset
from model.errors import DatasetError

SPACING_M = 100_000.0


def _prefixes(datasets: Sequence[PlaceDataset]) -> list[str]:
    names = [d.root.name for d in datasets]
    return names if len(set(names)) == len(names) else [str(k) for k in range(len(datasets))]


def merge(datasets: Sequence[PlaceDataset], out: Path, name: str | None = None) -> PlaceDataset:
    """Write the datasets as one into `out` (a new folder) and read it back."""
    if len(datasets) < 2:
        raise DatasetError("merging needs at least two datasets")
    first = datasets[0].header
    for d in datasets[1:]:
        for field in ("calibration", "train", "eval", "cloud_frame"):
            if getattr(d.header, field) != getattr(first, field):
                raise DatasetError(f"{d.root}: its {field} differs from {datasets[0].root}'s; merged datasets must"
                                   f" share it (one dataset has one {field})")
    if out.exists():
        raise DatasetError(f"{out} exists already; give a new folder")
    prefixes = _prefixes(datasets)
    runs, regions, pairs, samples = [], [], [], []
    for k, (prefix, d) in enumerate(zip(prefixes, datasets)):
        shift = k * SPACING_M
        rename = {run: f"{prefix}_{run}" for run in d.runs}
        runs += [rename[run] for run in d.runs]
        regions += [Region(f"{prefix}_{r.name}", r.northing_min, r.northing_max, r.easting_min + shift,
                           r.easting_max + shift) for r in d.header.test_regions]
        pairs += [(rename[q], rename[b]) for q, b in d.header.eval_pairs]
        samples += [dataclasses.replace(s, run=rename[s.run], easting=s.easting + shift) for s in d.samples]
    if any(not d.header.eval_pairs for d in datasets) and pairs:
        raise DatasetError("some inputs list eval_pairs and others do not; merge datasets of one protocol")
    header = Header(
        name=name or "+".join(prefixes),
        calibration=first.calibration,
        train=first.train,
        eval=first.eval,
        test_regions=tuple(regions),
        runs=tuple(runs),
        cloud_frame=first.cloud_frame,
        description=f"merged by `vxp merge` from {', '.join(str(d.root) for d in datasets)}; input k is shifted by"
        f" k x {SPACING_M:.0f} m in easting",
        eval_pairs=tuple(pairs),
    )
    out.mkdir(parents=True)
    try:
        write_dataset(out, header, samples)
        return read_dataset(out)
    except BaseException:
        shutil.rmtree(out, ignore_errors=True)
        raise


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("datasets", nargs="+", type=Path, help="place-dataset folders (each holds dataset.yaml)")
    parser.add_argument("--out", type=Path, required=True, help="new folder for the merged dataset")
    parser.add_argument("--name", help="the merged dataset's name (default: the inputs' names joined by '+')")


def run(args: argparse.Namespace) -> int:
    merged = merge([read_dataset(d) for d in args.datasets], args.out, args.name)
    print(f"wrote {args.out / HEADER_NAME}: {len(merged)} samples in {len(merged.runs)} runs from"
          f" {len(args.datasets)} datasets, {len(merged.header.test_regions)} test regions")
    return 0
