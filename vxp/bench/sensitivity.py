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
A method is one or more trained runs (`LABEL=RUN,RUN`: its training seeds); its figures are the mean over its runs
and, in (a), over the towns, with the lowest and highest of those in the pictures. Nothing is trained: the
descriptors are the runs' own (cached by `vxp eval`).
"""

from __future__ import annotations

import argparse
import shlex
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml
from matplotlib.figure import Figure

from common.report import command, relative, table, write_report
from model.data.format import PlaceDataset, read_dataset
from model.data.geometry import positives
from model.errors import VxpError
from model.eval.evaluate import MODES, evaluate_run, run_descriptors
from model.eval.recall import RunSamples, retrieval_recall
from model.figures import save_png
from vxp.bench import machine

CROSS_MODAL = ("2D-3D", "3D-2D")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--runs", nargs="+", required=True, metavar="[LABEL=]RUN[,RUN...]",
                        help="trained run folders (any method); several after one label (its seeds) are averaged")
    parser.add_argument("--dataset", nargs="+", type=Path, required=True, metavar="TOWN",
                        help="the towns the sampling study evaluates on (towns training never saw, whole; averaged)")
    parser.add_argument("--intervals", nargs="+", type=float, default=[5.0, 10.0, 20.0, 40.0], metavar="M",
                        help="sampling intervals in metres travelled (default 5 10 20 40)")
    parser.add_argument("--database-offset", type=float, default=5.0, metavar="M",
                        help="metres travelled before a database run's first kept sample (default 5, the paper's)")
    parser.add_argument("--offset-towns", nargs="*", type=Path, default=[],
                        help="towns generated with growing --scan-offset, for study (b)")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/sensitivity.md"), help="report to write")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def method_runs(specs: list[str]) -> dict[str, list[Path]]:
    """`--runs` as label -> run folders: `LABEL=RUN,RUN` (a method's seeds) or a bare RUN (labelled by its name)."""
    out: dict[str, list[Path]] = {}
    for spec in specs:
        label, _, folders = spec.rpartition("=")
        runs = [Path(f) for f in folders.split(",") if f]
        if not runs:
            raise VxpError(f"--runs {spec!r}: expected RUN or LABEL=RUN[,RUN...]")
        label = label or runs[0].name
        if label in out:
            raise VxpError(f"--runs: the label {label!r} is given twice (give each method one label)")
        out[label] = runs
    return out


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


Curve = dict[float, dict[str, list[tuple[float, float]]]]  # x -> mode -> (R@1, R@1%) of each run (and town)


def mean_cells(values: list[tuple[float, float]]) -> str:
    r1, r1p = np.mean(values, axis=0)
    return f"{r1:.1f} / {r1p:.1f}"


def plot_curves(curves: dict[str, Curve], xlabel: str, path: Path) -> Path:
    """One panel per cross-modal mode: each method's mean R@1 (solid) and R@1% (dashed) against the x values, the
    band between its lowest and highest run (and town) where it has several."""
    fig = Figure(figsize=(12, 4.5))
    for i, mode in enumerate(CROSS_MODAL):
        ax = fig.add_subplot(1, 2, i + 1)
        for j, (name, by_x) in enumerate(curves.items()):
            xs = sorted(by_x)
            for k, (style, what) in enumerate((("-o", "R@1"), ("--s", "R@1%"))):
                values = [np.array([v[k] for v in by_x[x][mode]]) for x in xs]
                ax.plot(xs, [v.mean() for v in values], style, color=f"C{j}", label=f"{name} {what}")
                if max(len(v) for v in values) > 1:
                    ax.fill_between(xs, [v.min() for v in values], [v.max() for v in values], color=f"C{j}",
                                    alpha=0.12, linewidth=0)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("recall (%)")
        ax.set_title(mode)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    return save_png(fig, path)


def run(args: argparse.Namespace) -> int:
    progress = not args.quiet
    methods = method_runs(args.runs)
    towns = [read_dataset(t) for t in args.dataset]
    # (a): per method and interval, every (run, town) study's row
    sampling: dict[str, dict[float, list[SamplingRow]]] = {}
    for name, runs in methods.items():
        for run_dir in runs:
            for town in towns:
                for row in sampling_study(run_dir, town, args.intervals, args.database_offset, progress):
                    sampling.setdefault(name, {}).setdefault(row.interval_m, []).append(row)
    offsets: dict[str, Curve] = {}
    for name, runs in methods.items():
        for run_dir in runs if args.offset_towns else []:
            for offset, recall in offset_study(run_dir, args.offset_towns, progress).items():
                for mode in CROSS_MODAL:
                    offsets.setdefault(name, {}).setdefault(offset, {}).setdefault(mode, []).append(recall[mode])
    pictures = args.out.with_suffix("")
    specs = [shlex.quote(f"{label}={','.join(relative(f) for f in folders)}") for label, folders in methods.items()]
    line = command("vxp bench sensitivity --runs", *specs, "--dataset", *args.dataset,
                   "--intervals", *(f"{i:g}" for i in args.intervals), "--database-offset", f"{args.database_offset:g}",
                   *(["--offset-towns", *args.offset_towns] if args.offset_towns else []), "--out", args.out)
    lines = ["# Sensitivity to sampling and to the camera-LiDAR offset", "", f"Command: `{line}`",
             f"Machine: {machine()}.", "", "Methods (each the mean over its runs, its training seeds):", ""]
    lines += [f"- {name}: {', '.join(map(relative, runs))}" for name, runs in methods.items()]
    lines += ["", "## (a) Query and database sampling interval", "",
              (f"{', '.join(f'`{relative(t)}`' for t in args.dataset)}, every run thinned to one sample per interval"
               f" travelled, database runs starting {args.database_offset:g} m later; every kept query-run sample a"
               " query; R@1 / R@1%, mean over ordered run pairs, then over the towns and the method's runs. Positives"
               " (the same for every method): their nearest and farthest distance over all queries of all towns, and"
               " their mean number per query. R@1% is R@1 where the thinned database holds fewer than 150"
               " samples."), "",
              *table(["method", "interval (m)", *CROSS_MODAL, "positives' range (m)", "positives per query"],
                     [[name, f"{interval:g}", *(mean_cells([r.recall[m] for r in rows]) for m in CROSS_MODAL),
                       (f"{min(r.positive_range_m[0] for r in rows):.1f} -"
                        f" {max(r.positive_range_m[1] for r in rows):.1f}"),
                       f"{np.mean([r.positives_per_query for r in rows]):.1f}"]
                      for name, by_interval in sampling.items() for interval, rows in by_interval.items()])]
    curves = {name: {x: {m: [r.recall[m] for r in rows] for m in CROSS_MODAL} for x, rows in by_interval.items()}
              for name, by_interval in sampling.items()}
    picture = plot_curves(curves, "sampling interval (m)", pictures / "sampling.png")
    lines += ["", f"![sampling]({picture.relative_to(args.out.parent).as_posix()})"]
    if offsets:
        lines += ["", "## (b) Camera-LiDAR offset of the rig", "",
                  ("Each town generated with `vxp synth --scan-offset M` (a sample's scan up to M m along the route"
                   " from its image), evaluated whole (every sample a query against every other run); R@1 / R@1%,"
                   " mean over the method's runs."), "",
                  *table(["method", "scan offset (m)", *CROSS_MODAL],
                         [[name, f"{offset:g}", *(mean_cells(recall[m]) for m in CROSS_MODAL)]
                          for name, by_offset in offsets.items() for offset, recall in sorted(by_offset.items())])]
        picture = plot_curves(offsets, "scan offset (m)", pictures / "offset.png")
        lines += ["", f"![offset]({picture.relative_to(args.out.parent).as_posix()})"]
    write_report(args.out, lines)
    print(f"wrote {args.out}")
    return 0
