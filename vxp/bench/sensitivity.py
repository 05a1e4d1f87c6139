"""`vxp bench sensitivity`: how cross-modal retrieval of trained runs (VXP, the baselines) changes with the sampling
of queries and database, the study of the VXP paper's supplementary (KITTI), and with the rig's camera-LiDAR
offset (issue 22).

(a) Sampling: each run of a town thinned to one sample every INTERVAL metres travelled, the database runs
    starting `--database-offset` metres later than the query runs (the paper samples both every 20 m with a 5 m
    start offset), every kept sample of the query run a query; 2D-3D and 3D-2D R@1 and R@1% per interval,
    averaged over the ordered run pairs, with the distance range of the positives and their number per query
    (the paper's table: a shorter interval gives more positives, and nearer ones).
(b) Offset: the runs evaluated whole on towns generated with a growing `vxp synth --scan-offset` (each sample's
    scan is taken up to that far along the route from its image), read from each town's synth_config.yaml.
Nothing is trained: the descriptors are the runs' own (cached by `vxp eval`).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml
from matplotlib.figure import Figure

from model.data.format import PlaceDataset, read_dataset
from model.data.geometry import positives
from model.errors import VxpError
from model.eval.evaluate import MODES, evaluate_run, run_descriptors
from model.eval.recall import RunSamples, retrieval_recall
from model.figures import save_png
from vxp.bench import machine

CROSS_MODAL = ("2D-3D", "3D-2D")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--runs", nargs="+", type=Path, required=True, help="trained run folders (any method)")
    parser.add_argument("--dataset", type=Path, required=True,
                        help="the town the sampling study evaluates on (a town training never saw, whole)")
    parser.add_argument("--intervals", nargs="+", type=float, default=[5.0, 10.0, 20.0, 40.0], metavar="M",
                        help="sampling intervals in metres travelled (default 5 10 20 40)")
    parser.add_argument("--database-offset", type=float, default=5.0, metavar="M",
                        help="metres travelled before a database run's first kept sample (default 5, the paper's)")
    parser.add_argument("--offset-towns", nargs="*", type=Path, default=[],
                        help="towns generated with growing --scan-offset, for study (b)")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/sensitivity.md"), help="report to write")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def thinned(xy: np.ndarray, interval_m: float, start_m: float = 0.0) -> np.ndarray:
    """Rows of a trajectory (N x 2, in driving order) kept when sampling it every `interval_m` metres travelled:
    the first row at least `start_m` along, then each row at least `interval_m` past the last kept one."""
    if interval_m <= 0 or start_m < 0:
        raise VxpError(f"sampling: the interval must be positive and the start offset not negative, got {interval_m}"
                       f" and {start_m}")
    travelled = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    kept, next_at = [], start_m
    for row, s in enumerate(travelled):
        if s >= next_at:
            kept.append(row)
            next_at = s + interval_m
    return np.asarray(kept, dtype=np.int64)


@dataclass(frozen=True)
class SamplingRow:
    interval_m: float
    recall: dict[str, tuple[float, float]]  # mode -> (R@1, R@1%), mean over run pairs
    positive_range_m: tuple[float, float]  # nearest and farthest positive over all queries
    positives_per_query: float


def sampling_study(run_dir: Path, dataset: PlaceDataset, intervals: list[float], database_offset_m: float,
                   progress: bool = True) -> list[SamplingRow]:
    descriptors = {m: run_descriptors(run_dir, dataset, m, progress) for m in ("image", "cloud")}
    samples = {run: RunSamples.from_dataset(dataset, run, "all") for run in dataset.runs}
    thresholds = dataset.header.eval
    rows = []
    for interval in intervals:
        as_query = {run: thinned(s.positions, interval) for run, s in samples.items()}
        as_database = {run: thinned(s.positions, interval, database_offset_m) for run, s in samples.items()}
        recall: dict[str, list[tuple[float, float]]] = {mode: [] for mode in CROSS_MODAL}
        distances, counts = [], []
        for q in dataset.runs:
            for d in dataset.runs:
                if q == d:
                    continue
                qs, ds, qi, di = samples[q], samples[d], as_query[q], as_database[d]
                truth = positives(qs.positions[qi], qs.yaws[qi], ds.positions[di], ds.yaws[di], thresholds,
                                  qs.times_s[qi], ds.times_s[di])
                for k, found in enumerate(truth):
                    counts.append(len(found))
                    distances += list(np.linalg.norm(ds.positions[di][found] - qs.positions[qi][k], axis=1))
                for mode in CROSS_MODAL:  # the positives above serve both modes
                    query_modality, database_modality = MODES[mode]
                    r = retrieval_recall(descriptors[query_modality][q][qi], descriptors[database_modality][d][di],
                                         truth)
                    if r.num_evaluated:
                        recall[mode].append((float(r.recall_at[0]), float(r.recall_at_1_percent)))
        rows.append(SamplingRow(
            interval,
            {mode: tuple(np.mean(values, axis=0)) if values else (float("nan"), float("nan"))
             for mode, values in recall.items()},
            (float(min(distances)), float(max(distances))) if distances else (float("nan"), float("nan")),
            float(np.mean(counts)) if counts else 0.0,
        ))
    return rows


def scan_offset_m(town: Path) -> float:
    path = town / "synth_config.yaml"
    try:
        return float(yaml.safe_load(path.read_text())["scan_offset_m"])
    except (OSError, KeyError, TypeError, ValueError, yaml.YAMLError) as err:
        raise VxpError(f"{path}: no scan_offset_m of a `vxp synth` town ({err})") from None


def offset_study(run_dir: Path, towns: list[Path], progress: bool = True
                 ) -> dict[float, dict[str, tuple[float, float]]]:
    """Scan offset -> mode -> (R@1, R@1%) of a run evaluated whole on each town."""
    out = {}
    for town in sorted(towns, key=scan_offset_m):
        results = evaluate_run(run_dir, read_dataset(town), list(CROSS_MODAL), run_dir / "eval" / f"offset-{town.name}",
                               progress=progress, queries="all")
        out[scan_offset_m(town)] = {m: (float(e.mean.recall_at[0]), float(e.mean.recall_at_1_percent))
                                    for m, e in results.items()}
    return out


def plot_curves(curves: dict[str, dict[float, dict[str, tuple[float, float]]]], xlabel: str, path: Path) -> Path:
    """One panel per cross-modal mode, R@1 (solid) and R@1% (dashed) of each run against the x values."""
    fig = Figure(figsize=(12, 4.5))
    for i, mode in enumerate(CROSS_MODAL):
        ax = fig.add_subplot(1, 2, i + 1)
        for j, (name, by_x) in enumerate(curves.items()):
            xs = sorted(by_x)
            ax.plot(xs, [by_x[x][mode][0] for x in xs], "-o", color=f"C{j}", label=f"{name} R@1")
            ax.plot(xs, [by_x[x][mode][1] for x in xs], "--s", color=f"C{j}", label=f"{name} R@1%")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("recall (%)")
        ax.set_title(mode)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    return save_png(fig, path)


def run(args: argparse.Namespace) -> int:
    progress = not args.quiet
    dataset = read_dataset(args.dataset)
    names = [Path(r).name for r in args.runs]
    if len(set(names)) != len(names):
        raise VxpError("--runs: give run folders with distinct names (the report labels each by its name)")
    sampling = {name: sampling_study(r, dataset, args.intervals, args.database_offset, progress)
                for name, r in zip(names, args.runs)}
    offsets = {name: offset_study(r, args.offset_towns, progress) for name, r in zip(names, args.runs)} \
        if args.offset_towns else {}
    pictures = args.out.with_suffix("")
    lines = ["# Sensitivity to sampling and to the camera-LiDAR offset", "",
             f"Command: `vxp bench sensitivity --runs {' '.join(map(str, args.runs))} --dataset {args.dataset}"
             f" --intervals {' '.join(f'{i:g}' for i in args.intervals)} --database-offset {args.database_offset:g}"
             + (f" --offset-towns {' '.join(map(str, args.offset_towns))}" if args.offset_towns else "")
             + f" --out {args.out}`", f"Machine: {machine()}.", "",
             "## (a) Query and database sampling interval", "",
             (f"`{args.dataset}`, every run thinned to one sample per interval travelled, database runs starting"
              f" {args.database_offset:g} m later; every kept query-run sample a query; R@1 / R@1%, mean over ordered"
              " run pairs. Positives: their nearest and farthest distance over all queries, and their mean number per"
              " query."), "",
             "| run | interval (m) | 2D-3D | 3D-2D | positives' range (m) | positives per query |",
             "|---|---|---|---|---|---|"]
    for name, rows in sampling.items():
        for row in rows:
            cells = [f"{row.recall[m][0]:.1f} / {row.recall[m][1]:.1f}" for m in CROSS_MODAL]
            low, high = row.positive_range_m
            lines.append(f"| {name} | {row.interval_m:g} | {' | '.join(cells)} | {low:.1f} - {high:.1f} |"
                         f" {row.positives_per_query:.1f} |")
    curves = {name: {row.interval_m: row.recall for row in rows} for name, rows in sampling.items()}
    picture = plot_curves(curves, "sampling interval (m)", pictures / "sampling.png")
    lines += ["", f"![sampling]({picture.relative_to(args.out.parent).as_posix()})"]
    if offsets:
        lines += ["", "## (b) Camera-LiDAR offset of the rig", "",
                  "Each town generated with `vxp synth --scan-offset M` (a sample's scan up to M m along the route from"
                  " its image), evaluated whole; R@1 / R@1%.", "", "| run | scan offset (m) | 2D-3D | 3D-2D |",
                  "|---|---|---|---|"]
        for name, by_offset in offsets.items():
            for offset, recall in by_offset.items():
                cells = [f"{recall[m][0]:.1f} / {recall[m][1]:.1f}" for m in CROSS_MODAL]
                lines.append(f"| {name} | {offset:g} | {' | '.join(cells)} |")
        picture = plot_curves(offsets, "scan offset (m)", pictures / "offset.png")
        lines += ["", f"![offset]({picture.relative_to(args.out.parent).as_posix()})"]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines) + "\n", encoding="utf-8")
    print(f"wrote {args.out}")
    return 0
