"""`vxp split DATASET --out DIR`: a validation dataset carved from a dataset's training area.

Settings (epochs, learning rates, heads) must be chosen without looking at the test regions, or the reported
recall is tuned on the test set. The validation dataset makes that honest with no change to any other command:
it holds only the samples outside the test regions (the test places are gone, not merely unused) and puts new
boxes of the test regions' sizes inside the remaining training area as its `test_regions`. Training on it
trains on the rest; `vxp eval` on it scores the validation boxes; whatever wins there is then trained once on
the real split and evaluated on the real test regions.

The folder holds only the header and the runs' CSVs; images and clouds stay where they are, referenced by
relative paths, so the validation dataset breaks if either folder is moved apart.
"""

from __future__ import annotations

import argparse
import dataclasses
import shutil
from pathlib import Path

import numpy as np

from model.data.format import HEADER_NAME, PlaceDataset, Region, read_dataset, write_dataset
from model.data.geometry import in_test_regions
from model.errors import DatasetError


def _overlaps(a: Region, b: Region) -> bool:
    return not (
        a.northing_max < b.northing_min
        or b.northing_max < a.northing_min
        or a.easting_max < b.easting_min
        or b.easting_max < a.easting_min
    )


def validation_regions(dataset: PlaceDataset, count: int | None = None, seed: int = 0) -> tuple[Region, ...]:
    """`count` boxes (default: as many as the test regions) with the test regions' sizes in turn, each centred
    on a training sample, overlapping neither a test region nor each other, and holding at least half as many
    samples as the emptiest test region. Like the test regions, they border training samples directly. Candidates
    are tried in an order fixed by `seed`."""
    header = dataset.header
    if not header.test_regions:
        raise DatasetError(f"{dataset.root}: the dataset has no test regions to size validation regions by")
    count = len(header.test_regions) if count is None else count
    if count < 1:
        raise DatasetError(f"--regions must be at least 1, got {count}")
    xy = dataset.positions()
    inside_test = in_test_regions(xy, header.test_regions)
    train_xy = xy[~inside_test]
    least = min(int(r.contains(xy[:, 0], xy[:, 1]).sum()) for r in header.test_regions)
    placed: list[Region] = []
    order = np.random.default_rng(seed).permutation(len(train_xy))
    for k in range(count):
        size = header.test_regions[k % len(header.test_regions)]
        half_n = (size.northing_max - size.northing_min) / 2
        half_e = (size.easting_max - size.easting_min) / 2
        for i in order:
            n, e = (float(v) for v in train_xy[i])
            box = Region(f"validation_{k}", n - half_n, n + half_n, e - half_e, e + half_e)
            if any(_overlaps(box, other) for other in (*header.test_regions, *placed)):
                continue
            if box.contains(train_xy[:, 0], train_xy[:, 1]).sum() * 2 >= least:
                placed.append(box)
                break
        else:
            raise DatasetError(
                f"{dataset.root}: room for only {len(placed)} validation region(s) of the test regions' sizes"
                f" outside the test regions; ask for fewer with --regions"
            )
    return tuple(placed)


def write_validation_dataset(dataset: PlaceDataset, out: Path, count: int | None = None, seed: int = 0) -> PlaceDataset:
    """Write the validation dataset of `dataset` to `out` (see the module docstring) and read it back."""
    regions = validation_regions(dataset, count, seed)
    outside = ~in_test_regions(dataset.positions(), dataset.header.test_regions)
    samples = [s for s, keep in zip(dataset.samples, outside) if keep]
    runs = tuple(r for r in dataset.header.runs if any(s.run == r for s in samples))
    header = dataclasses.replace(
        dataset.header,
        name=f"{dataset.header.name}-validation",
        description=(
            f"Validation split of {Path(dataset.root).resolve()} (vxp split, seed {seed}): its test regions' samples"
            f" removed; test_regions are validation boxes inside its training area. {dataset.header.description}"
        ).strip(),
        test_regions=regions,
        runs=runs,
        eval_pairs=tuple(p for p in dataset.header.eval_pairs if p[0] in runs and p[1] in runs),
    )
    write_dataset(out, header, samples)
    return read_dataset(out)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dataset", type=Path, help="place-dataset folder (holds dataset.yaml)")
    parser.add_argument("--out", type=Path, required=True, help="folder for the validation dataset")
    parser.add_argument("--regions", type=int, help="number of validation regions (default: as many as test regions)")
    parser.add_argument("--seed", type=int, default=0, help="fixes where the validation regions go")
    parser.add_argument("--force", action="store_true", help="replace an existing dataset in --out")


def run(args: argparse.Namespace) -> int:
    source = read_dataset(args.dataset)
    out = Path(args.out)
    if out.resolve() == Path(args.dataset).resolve():
        raise DatasetError(f"--out {out}: is the source dataset itself")
    if out.exists() and any(out.iterdir()):
        if not (args.force and (out / HEADER_NAME).is_file()):
            raise DatasetError(f"--out {out}: not empty (--force replaces a place dataset there)")
        shutil.rmtree(out)
    validation = write_validation_dataset(source, out, args.regions, args.seed)
    queries = in_test_regions(validation.positions(), validation.header.test_regions).sum()
    print(
        f"{out}: {len(validation)} of {len(source)} samples (the test regions' {len(source) - len(validation)}"
        f" removed), {len(validation.header.test_regions)} validation regions holding {queries} samples"
    )
    return 0
