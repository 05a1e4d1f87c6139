"""`vxp bench synthetic`: the whole study on the `small` synthetic town, written to benchmarks/synthetic.md
(its pictures, the variants' Recall@K and the VXP run's curves, to benchmarks/synthetic/).

From a fixed seed: generate the town, train the image network twice (the CPU preset's ImageNet MobileNetV2 and
a from-scratch small ViT, the backbone comparison), then with the preset's image network train
- VXP: stage 2 (local) then stage 3 (global, initialised from stage 2),
- global-only: stage 3 from scratch (the paper's first ablation),
- Ortho-VXP: stages 2 and 3 with the orthographic projection (the paper's second ablation),
and the paper's baselines, each with its method's preset for the study's (model/presets/METHOD-PRESET.yaml):
- cattaneo: Cattaneo et al. (2020), its student regressing the teacher's descriptor (the teacher is the VXP run's
  image network where the presets give the same one, as on the CPU),
- liploc: LIP-Loc (2024), both encoders trained together with the CLIP loss,
and evaluate every variant in all four modes on the test regions. `--cloud-seeds` repeats the cross-modal
variants with other training seeds (on the same image network, except LIP-Loc's, which trains its own), since a
single run of them moves by several points with float rounding alone. Finished stages are reused, so an interrupted
study resumes. Nothing is tuned on the test regions: every value comes from the preset (`cpu`, or `--preset`, e.g.
`cpu-wide`, with `--set` overrides).

Generalisation (the protocol that matters to a user, who queries streets training never saw): `--train-towns`
trains on several towns (generated from those seeds, merged by model/data/merge.py: the in-town protocol then
uses every training town's test regions), and `--test-towns` / `--val-towns` evaluate every variant on whole
towns of other seeds that training never saw: every run, every place, each sample a query against every other
run. Validation towns are for choosing settings; test towns only for the report.
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from common import report
from model.config import preset_names, read_preset
from model.data.format import HEADER_NAME, PlaceDataset, read_dataset
from model.data.geometry import train_test_split
from model.data.loading import ImageCache, cloud_tensor
from model.data.merge import merge
from model.data.subsample import evenly
from model.device import DEVICE_HELP, resolve_device
from model.errors import VxpError
from model.eval.evaluate import MODES, evaluate_run, run_descriptors
from model.eval.plots import plot_recall_panels
from model.eval.recall import Evaluation
from model.nets.loaders import checkpoint_path, load_cloud_network, load_image_network
from model.synth import town
from model.train import (
    CONFIG_NAME,
    lock_run,
    new_run_config,
    read_run_config,
    reuse_image_network,
    save_run_config,
    train_stage,
)
from vxp.bench import machine


@dataclass(frozen=True)
class Variant:
    """How one variant of the study trains: `overrides` of the study's preset, the stages it trains, and the run
    whose image network it reuses (when that network's config and schedule are its own). A baseline of the paper
    (issue 22) trains with its method's own preset for the study's (`variant_preset`)."""

    overrides: tuple[str, ...] = ()
    stages: tuple[str, ...] = ("image", "local", "global")
    image_from: str | None = None
    method: str = "vxp"


VARIANTS: dict[str, Variant] = {
    "vxp": Variant(),
    "global-only": Variant(("train_global.init=scratch",), ("global",), "vxp"),
    "ortho-vxp": Variant(("cloud.projection=ortho",), ("local", "global"), "vxp"),
    "vit-image": Variant(
        ("image.backbone=vit", "image.pretrained=null", "image.vit_patch_size=16", "image.vit_embed_dim=192",
         "image.vit_depth=6", "image.vit_num_heads=3",
         # stage 1's learning rate (docs/reference.md#optimisers): the preset's raised one collapsed the from-scratch
         # ViT in an earlier study (benchmarks/synthetic-one-town.md)
         "train_image.lr=1e-5"),
        ("image",),
    ),
    # Cattaneo et al.'s teacher is the VXP run's image network where its preset's is the same (on the CPU)
    "cattaneo": Variant(stages=("image", "global"), image_from="vxp", method="cattaneo"),
    "liploc": Variant(stages=("liploc",), method="liploc"),
}


def variant_preset(variant: Variant, preset: str) -> str:
    """The preset a variant's runs start from: the study's, or for a baseline METHOD-PRESET (METHOD for `paper`)."""
    if variant.method == "vxp":
        return preset
    name = variant.method if preset == "paper" else f"{variant.method}-{preset}"
    if name not in preset_names():
        raise VxpError(f"the {variant.method} baseline has no preset for the study's preset {preset!r} (expected "
                       f"model/presets/{name}.yaml); leave it out with --variants")
    return name


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", type=Path, default=Path("data/town-small"),
                        help="synthetic town folder (made if missing)")
    parser.add_argument("--runs", type=Path, default=Path("runs/bench-synthetic"), help="folder for the run folders")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/synthetic.md"), help="report to write")
    parser.add_argument("--seed", type=int, default=0, help="town and training seed")
    parser.add_argument("--preset", default="cpu", help="preset of every run (the variants override it); new runs only")
    parser.add_argument("--cloud-seeds", nargs="+", type=int, default=[], metavar="SEED",
                        help="more training seeds for stages 2 and 3 of the cross-modal variants (runs VARIANT-seedN, "
                        "reusing the image network of the --seed run); the report adds each seed's row and the mean")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a preset value in every new run (e.g. train_local.epochs=3)")
    parser.add_argument("--train-towns", nargs="+", type=int, metavar="SEED",
                        help="train on these towns (merged; default: the --seed town alone); each town of another seed"
                        " than --seed is DATA's sibling folder town-small-seedN, generated if missing")
    parser.add_argument("--val-towns", nargs="+", type=int, default=[], metavar="SEED",
                        help="whole towns never trained on, evaluated to choose settings")
    parser.add_argument("--test-towns", nargs="+", type=int, default=[], metavar="SEED",
                        help="whole towns never trained on, evaluated for the report (choose nothing on them)")
    parser.add_argument("--variants", nargs="+", choices=list(VARIANTS), default=list(VARIANTS),
                        help="variants to train now (several processes can share the work); the report covers every "
                        "variant whose training has finished")
    parser.add_argument("--report-only", action="store_true",
                        help="train nothing: evaluate the finished runs and write the report")
    parser.add_argument("--device", default="auto", help=f"where to train and evaluate: {DEVICE_HELP}")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def town_folder(data: Path, seed: int, study_seed: int) -> Path:
    """The folder of the `small` town of a seed: DATA itself for the study's seed, else DATA's sibling."""
    return data if seed == study_seed else data.parent / f"town-small-seed{seed}"


def ensure_town(folder: Path, seed: int, progress: bool) -> tuple[PlaceDataset, float | None]:
    """The town in `folder`, generated first (seconds returned) when missing."""
    seconds = None
    if not (folder / HEADER_NAME).is_file():
        start = time.time()
        town.generate(town.preset("small", seed), folder, progress)
        seconds = time.time() - start
    return read_dataset(folder), seconds


def training_data(data: Path, seeds: list[int], study_seed: int, progress: bool) -> tuple[Path, float | None]:
    """The training dataset's folder: the one town, or the towns merged (made once) beside DATA."""
    towns = [ensure_town(town_folder(data, s, study_seed), s, progress) for s in seeds]
    seconds = sum(t for _, t in towns if t is not None) or None
    if len(seeds) == 1:
        return town_folder(data, seeds[0], study_seed), seconds
    folder = data.parent / ("town-small-train-" + "-".join(map(str, seeds)))
    if not (folder / HEADER_NAME).is_file():
        merge([d for d, _ in towns], folder, name=f"small towns {', '.join(map(str, seeds))}")
    return folder, seconds


def _train(run_dir: Path, dataset, preset: str, overrides: list[str], stages: tuple[str, ...], image_from: Path | None,
           data: Path, seed: int, progress: bool, device: torch.device) -> None:
    """Train (or resume) a run's `stages`, first copying `image_from`'s image network when the run's method has an
    image stage and the two runs' image network, its schedule and the dataset are the same (otherwise the image
    stage, where it is one of `stages`, trains its own)."""
    if (run_dir / CONFIG_NAME).is_file():
        cfg = read_run_config(run_dir)
    else:
        cfg = new_run_config(data, preset, [f"seed={seed}", *overrides])
        save_run_config(run_dir, cfg)
    with lock_run(run_dir):
        if image_from is not None and "image" in cfg.stages:
            source = read_run_config(image_from)
            same = (source.image, source.train_image, source.dataset) == (cfg.image, cfg.train_image, cfg.dataset)
            if same or "image" not in stages:  # a run that cannot train its own: reuse_image_network says why not
                reuse_image_network(run_dir, image_from, cfg)
        for stage in stages:
            train_stage(run_dir, dataset, cfg, stage, progress, device)


def descriptor_fit(image: np.ndarray, cloud: np.ndarray) -> tuple[float, float]:
    """How well cloud descriptors copy the image descriptors of the same samples (rows): R^2 = 1 - SSE / SST
    (1: a perfect copy, 0: no better than the image descriptors' mean) and the spread ratio, the cloud
    descriptors' mean per-dimension standard deviation over the image descriptors' (below 1: shrunk toward
    the mean, as a regression that explains little of its target is)."""
    sse = float(((cloud - image) ** 2).sum())
    sst = float(((image - image.mean(0)) ** 2).sum())
    return 1.0 - sse / sst, float(cloud.std(0).mean() / image.std(0).mean())


def _fit_by_split(run_dir: Path, dataset: PlaceDataset) -> dict[str, tuple[float, float]]:
    image = run_descriptors(run_dir, dataset, "image", progress=False)
    cloud = run_descriptors(run_dir, dataset, "cloud", progress=False)
    position = {int(i): (run, k) for run in dataset.runs for k, i in enumerate(dataset.run_indices(run))}
    out = {}
    for split, indices in zip(("training samples", "test regions"), train_test_split(dataset)):
        rows = [position[int(i)] for i in indices]
        out[split] = descriptor_fit(np.stack([image[r][k] for r, k in rows]), np.stack([cloud[r][k] for r, k in rows]))
    return out


def finished(run_dir: Path, variant: str) -> bool:
    """Whether a run's training is done: its image network, and for a cross-modal variant its cloud network."""
    stages = ("image",) if VARIANTS[variant].stages == ("image",) else ("image", "global")
    return all(checkpoint_path(run_dir, stage).is_file() for stage in stages)


def _runs_of(variant: str, seed: int, cloud_seeds: list[int]) -> list[tuple[str, int]]:
    """(run folder name, training seed) of a variant: the study seed's run, then one per extra cloud-stage seed."""
    names = [(variant, seed)]
    if VARIANTS[variant].stages != ("image",):
        names += [(f"{variant}-seed{s}", s) for s in cloud_seeds if s != seed]
    return names


def _stage_time(run_dir: Path, stage: str) -> float | None:
    path = run_dir / stage / "summary.json"
    return json.loads(path.read_text())["wall_time_s"] if path.is_file() else None


TIMED_STAGES = ("image", "local", "global", "liploc")
ENCODE_SAMPLES = 20


def encode_times(run_dir: Path, dataset: PlaceDataset, samples: int = ENCODE_SAMPLES) -> tuple[float, float]:
    """Median milliseconds to encode one image and one scan with a run's trained networks (eager, CPU, batch 1),
    over `samples` samples spread over the dataset."""
    image_net, cfg = load_image_network(run_dir)
    cloud_net = load_cloud_network(checkpoint_path(run_dir, "global"))
    indices = evenly(len(dataset.samples), samples)
    images = ImageCache(dataset, indices, cfg.image_width, cfg.image_height, progress=False)
    image_ms, cloud_ms = [], []
    with torch.inference_mode():
        for i in indices:
            image, cloud = images.tensor(int(i))[None], cloud_tensor(dataset, int(i))
            start = time.perf_counter()
            image_net(image)
            middle = time.perf_counter()
            cloud_net(cloud)
            image_ms.append(1e3 * (middle - start))
            cloud_ms.append(1e3 * (time.perf_counter() - middle))
    return float(np.median(image_ms)), float(np.median(cloud_ms))


def _pct(x: float) -> str:
    return "n/a" if np.isnan(x) else f"{x:.1f}"


def _cells(*evaluations: dict[str, Evaluation]) -> list[str]:
    """R@1 / R@1% per mode, averaged over the given evaluations (several seeds of one variant)."""
    cells = []
    for m in MODES:
        if not all(m in e for e in evaluations):
            cells.append("-")
            continue
        r1 = float(np.mean([e[m].mean.recall_at[0] for e in evaluations]))
        r1p = float(np.mean([e[m].mean.recall_at_1_percent for e in evaluations]))
        cells.append(f"{_pct(r1)} / {_pct(r1p)}")
    return cells


# pictures of the VXP run copied beside the report: run-relative source -> name in the pictures folder
VXP_PICTURES = {
    "eval/recall_at_k.png": "vxp_recall_at_k.png",
    "eval/results.md": "vxp_results.md",
    "eval/retrievals_2D-3D.png": "vxp_retrievals_2D-3D.png",
    **{f"{stage}/loss_curve.png": f"vxp_{stage}_loss.png" for stage in ("image", "local", "global")},
}


def recall_panels(cross: dict[str, list[dict[str, Evaluation]]], image: dict[str, list[dict[str, Evaluation]]]
                  ) -> dict[str, dict[str, np.ndarray]]:
    """Mode -> variant -> mean Recall@K curve: the cross-modal and 3D-3D modes over `cross` (a variant's
    evaluations: seeds, towns), 2D-2D over `image` (only the variants with their own image network: the others'
    curve would be VXP's again)."""
    panels: dict[str, dict[str, np.ndarray]] = {}
    for mode in MODES:
        for variant, evaluations in (image if mode == "2D-2D" else cross).items():
            curves = [e[mode].mean.recall_at for e in evaluations if mode in e]
            if curves:
                panels.setdefault(mode, {})[variant] = np.mean(curves, axis=0)
    return panels


def own_image_network(variant: str, runs: Path) -> bool:
    """Whether a variant's image network is its own, not the VXP run's (copied: the same checkpoint bytes)."""
    spec = VARIANTS[variant]
    if variant == "vxp" or spec.image_from is None:
        return True
    if "image" not in spec.stages:
        return False
    mine, theirs = checkpoint_path(runs / variant, "image"), checkpoint_path(runs / spec.image_from, "image")
    return not (mine.is_file() and theirs.is_file() and mine.read_bytes() == theirs.read_bytes())


def write_pictures(
    folder: Path, results: dict[str, dict[str, Evaluation]], seeds: dict[str, list[tuple[str, int]]], runs: Path,
    towns: dict[int, dict[str, dict[str, Evaluation]]] | None = None,
) -> list[Path]:
    """Recall@K of every trained variant per mode on the test regions (seed means) and, given `towns` (the
    held-out test towns' evaluations per run), on those towns (means over towns and seeds); then the VXP run's
    own pictures, into `folder`."""
    colors = {variant: f"C{i}" for i, variant in enumerate(VARIANTS)}
    written = []
    in_town = recall_panels(
        {v: [results[n] for n, _ in runs_ if n in results] for v, runs_ in seeds.items()},
        {v: [results[v]] for v in seeds if v in results and own_image_network(v, runs)})  # the study seed's
    if in_town:
        title = "Recall@K on the training towns' test regions (cloud variants: mean over their cloud-stage seeds)"
        written.append(plot_recall_panels(in_town, folder / "recall_by_variant.png", title, colors))
    held_out = recall_panels(
        {v: [e[n] for e in (towns or {}).values() for n, _ in runs_ if n in e] for v, runs_ in seeds.items()},
        {v: [e[v] for e in (towns or {}).values() if v in e] for v in seeds if own_image_network(v, runs)})
    if held_out:
        title = f"Recall@K on {len(towns)} held-out test town(s) (mean over the towns and the cloud-stage seeds)"
        written.append(plot_recall_panels(held_out, folder / "recall_held_out.png", title, colors))
    for source, name in VXP_PICTURES.items():
        if (runs / "vxp" / source).is_file():
            folder.mkdir(parents=True, exist_ok=True)
            written.append(Path(shutil.copyfile(runs / "vxp" / source, folder / name)))
    return written


def held_out_lines(title: str, note: str, towns: dict[int, dict[str, dict[str, Evaluation]]],
                   seeds: dict[str, list[tuple[str, int]]]) -> list[str]:
    """A report section: per variant the mean over every (town, cloud-stage seed) evaluated, then each one's row,
    then VXP per condition pair (the mean over those evaluations of each pair's figures). `towns`: town seed ->
    run name -> evaluation."""
    if not towns:
        return []
    done = {v: [(seed, town, results[name])
                for name, seed in runs_ for town, results in towns.items() if name in results]
            for v, runs_ in seeds.items()}
    done = {v: rows for v, rows in done.items() if rows}
    lines = ["", f"## {title}", "", note, "",
             *report.table(["variant", "towns x seeds", *MODES],
                           [[variant, f"{len({t for _, t, _ in rows})} x {len({s for s, _, _ in rows})}",
                             *_cells(*[e for _, _, e in rows])] for variant, rows in done.items()]),
             "", "Each town and seed:", "",
             *report.table(["variant", "seed", "town seed", *MODES],
                           [[variant, seed, town, *_cells(e)]
                            for variant, rows in done.items() for seed, town, e in rows])]
    if "vxp" in done:
        vxp = [e for _, _, e in done["vxp"]]
        caption = (f"VXP per condition pair, mean over {len(vxp)} town-and-seed evaluation(s)"
                   " (query -> database; R@1 / R@1%):")
        lines += ["", caption, "", *condition_rows(vxp)]
    return lines


def condition_rows(evaluations: list[dict[str, Evaluation]]) -> list[str]:
    """A table of R@1 / R@1% per (query condition -> database condition) and mode, each cell the mean over the
    evaluations (one run's, or one per town) that have that pair with queries evaluated. Pairs without (on merged
    towns, the runs of two towns, which share no place) have no row."""
    modes = [m for m in MODES if any(m in e for e in evaluations)]
    rows = []
    for key in sorted({k for e in evaluations for m in modes if m in e for k in e[m].by_condition}):
        cells = []
        for m in modes:
            found = [e[m].by_condition[key] for e in evaluations if m in e and key in e[m].by_condition]
            found = [r for r in found if r.num_pairs]
            if not found:
                cells.append("-")
                continue
            r1 = float(np.mean([r.recall_at[0] for r in found]))
            r1p = float(np.mean([r.recall_at_1_percent for r in found]))
            cells.append(f"{_pct(r1)} / {_pct(r1p)}")
        if any(cell != "-" for cell in cells):
            rows.append([f"{key[0]} -> {key[1]}", *cells])
    return report.table(["query -> database", *modes], rows)


def write_report(
    path: Path,
    results: dict[str, dict[str, Evaluation]],
    fits: dict[str, dict[str, tuple[float, float]]],
    seeds: dict[str, list[tuple[str, int]]],
    runs: Path,
    command: str,
    synth_s: float | None,
    missing: list[str],
    preset: str = "cpu",
    pictures: Sequence[Path] = (),
    held_out: Sequence[str] = (),
    encode_ms: dict[str, tuple[float, float]] | None = None,
) -> None:
    lines = [
        f"# Synthetic-town benchmark (`{preset}` preset)",
        "",
        f"Command: `{command}`",
        f"Machine: {machine()}.",
        ("Protocol: queries are the query run's samples inside the training towns' test regions, the database is"
         " the whole other run; every ordered pair of different runs, averaged (model/eval/recall.py). Positives"
         " within 20 m and 0.5 rad."),
        "",
        "## In-town: the training towns' test regions (mean over run pairs; R@1 / R@1%, percent)",
        "",
        "Each variant's mean over its finished cloud-stage seeds (the seeds' own rows follow).",
        "",
    ]
    finished = {v: [(n, s) for n, s in runs_ if n in results] for v, runs_ in seeds.items()}
    lines += report.table(["variant", "seeds", *MODES], [[variant, len(runs_), *_cells(*[results[n] for n, _ in runs_])]
                                                         for variant, runs_ in finished.items() if runs_])
    repeated = {v: r for v, r in finished.items() if len(r) > 1}
    if repeated:
        lines += ["", "In-town, each cloud-stage seed (same image network; R@1 / R@1%):", "",
                  *report.table(["variant", "seed", *MODES], [[variant, seed, *_cells(results[name])]
                                                               for variant, runs_ in repeated.items()
                                                               for name, seed in runs_])]
    if "vxp" in results:
        lines += ["", "In-town, VXP per condition pair (query condition -> database condition; R@1 / R@1%):", "",
                  *condition_rows([results["vxp"]])]
    lines += list(held_out)
    if fits:
        lines += ["", "## How well the cloud descriptor copies the image descriptor", "",
                  ("R^2 of each sample's cloud descriptor against its image descriptor (1: a copy, 0: no better than"
                   " the image descriptors' mean) and the spread ratio (cloud over image per-dimension standard"
                   " deviation)."),
                  "", *report.table(["variant", "R^2 training samples", "R^2 test regions", "spread training",
                                     "spread test"],
                                    [[name, f"{fit['training samples'][0]:.3f}", f"{fit['test regions'][0]:.3f}",
                                      f"{fit['training samples'][1]:.2f}", f"{fit['test regions'][1]:.2f}"]
                                     for name, fit in fits.items()])]
    lines += ["", "## Training time per stage (wall clock, seconds)", "",
              ("Each stage's time as it ran: runs trained side by side (`--variants` in several processes) shared the"
              " cores, and a stage reused from another run (global-only's and Ortho-VXP's image stage is VXP's) shows"
              " that run's time. LIP-Loc trains both its encoders in its one stage."), "",
              *report.table(["run", *TIMED_STAGES],
                            [[name, *("-" if t is None else f"{t:.0f}"
                                      for t in (_stage_time(runs / name, stage) for stage in TIMED_STAGES))]
                             for name in [n for runs_ in seeds.values() for n, _ in runs_]])]
    if encode_ms:
        lines += ["", "## Encode time (milliseconds per sample)", "",
                  ("The trained networks in eager PyTorch on the CPU, one sample at a time, at this process's threads:"
                   f" the median over {ENCODE_SAMPLES} samples of the training data (the exported encoders:"
                   " `vxp bench encoders`)."), "",
                  *report.table(["run", "image", "cloud"],
                                [[name, f"{image:.1f}", f"{cloud:.1f}"] for name, (image, cloud) in encode_ms.items()])]
    if synth_s is not None:
        lines += ["", f"Generating the town took {synth_s:.0f} s."]
    if missing:
        lines += ["", f"Not trained yet (the study resumes where it stopped): {', '.join(missing)}."]
    lines += ["", ("Per-run details: `RUN/eval/results.md`, recall curves `RUN/eval/recall_at_k.png`,"
                   " loss curves `RUN/<stage>/loss_curve.png`.")]
    relative = [p.relative_to(path.parent).as_posix() for p in pictures]
    if relative:
        lines += ["", "## Pictures", "",
                  "Copies of the VXP run's pictures and the variants' Recall@K, written by this command:", ""]
        for r in relative:  # one paragraph each: consecutive images would render side by side
            lines += [f"![{Path(r).stem}]({r})" if r.endswith(".png") else f"[{Path(r).name}]({r})", ""]
    report.write_report(path, lines)


def evaluate_towns(args: argparse.Namespace, seeds: list[int], variants: dict[str, list[tuple[str, int]]],
                   progress: bool, device: torch.device) -> dict[int, dict[str, dict[str, Evaluation]]]:
    """Per held-out town, every finished run's evaluation on the whole town (every cloud-stage seed of each
    variant), keyed by run name."""
    out: dict[int, dict[str, dict[str, Evaluation]]] = {}
    for seed in seeds:
        town, _ = ensure_town(town_folder(args.data, seed, args.seed), seed, progress)
        out[seed] = {}
        for variant, runs_ in variants.items():
            for name, _ in runs_:
                run_dir = args.runs / name
                if finished(run_dir, variant):
                    modes = ["2D-2D"] if VARIANTS[variant].stages == ("image",) else list(MODES)
                    out[seed][name] = evaluate_run(run_dir, town, modes, run_dir / "eval" / f"town-seed{seed}",
                                                   progress=progress, device=device, queries="all")
    return out


def run(args: argparse.Namespace) -> int:
    progress = not args.quiet
    device = resolve_device(args.device)
    read_preset(args.preset)  # an unknown preset fails here, not after the town is generated
    train_seeds = args.train_towns or [args.seed]
    held_out = set(args.val_towns) | set(args.test_towns)
    if held_out & set(train_seeds) or set(args.val_towns) & set(args.test_towns):
        raise VxpError("--train-towns, --val-towns and --test-towns must be different towns")
    data, synth_s = training_data(args.data, train_seeds, args.seed, progress)
    dataset = read_dataset(data)
    seeds = {variant: _runs_of(variant, args.seed, args.cloud_seeds) for variant in VARIANTS}
    training = [] if args.report_only else args.variants
    presets = {variant: variant_preset(VARIANTS[variant], args.preset) for variant in training}  # fail before training
    for variant in training:
        spec = VARIANTS[variant]
        for name, seed in seeds[variant]:
            # the study seed's run reuses its variant's image source; another cloud-stage seed, that run's
            source = spec.image_from if name == variant else variant
            _train(args.runs / name, dataset, presets[variant], [*args.overrides, *spec.overrides], spec.stages,
                   None if source is None else args.runs / source, data, seed, progress, device)
    results: dict[str, dict[str, Evaluation]] = {}
    fits: dict[str, dict[str, tuple[float, float]]] = {}
    for variant, spec in VARIANTS.items():
        for name, _ in seeds[variant]:
            run_dir = args.runs / name
            if finished(run_dir, variant):
                modes = ["2D-2D"] if spec.stages == ("image",) else list(MODES)
                results[name] = evaluate_run(run_dir, dataset, modes, progress=progress, device=device)
                if spec.stages != ("image",):
                    fits[name] = _fit_by_split(run_dir, dataset)
    test_towns = evaluate_towns(args, args.test_towns, seeds, progress, device)
    sections = held_out_lines(
        "Held-out test towns (whole towns training never saw; R@1 / R@1%)",
        "Every sample of every run of the town is a query against every other run of it (ordered pairs, as"
        " `vxp eval --dataset TOWN --queries all`); nothing was chosen on these towns. First each variant's mean"
        " over its towns and cloud-stage seeds.",
        test_towns, seeds)
    sections += held_out_lines(
        "Validation towns (whole towns training never saw, for choosing settings; R@1 / R@1%)",
        "The same protocol as the test towns, on towns kept for choosing settings (benchmarks/validation.md).",
        evaluate_towns(args, args.val_towns, seeds, progress, device), seeds)
    options = [("data", args.data), ("runs", args.runs), ("out", args.out), ("seed", args.seed)]
    if args.preset != "cpu":
        options.append(("preset", args.preset))
    options += [("set", value) for value in args.overrides]
    for flag, values in (("train-towns", args.train_towns), ("val-towns", args.val_towns),
                         ("test-towns", args.test_towns), ("cloud-seeds", args.cloud_seeds)):
        if values:
            options.append((flag, " ".join(map(str, values))))
    command = report.command("vxp bench synthetic", *(part for k, v in options for part in (f"--{k}", v)))
    missing = [n for runs_ in seeds.values() for n, _ in runs_ if n not in results]
    pictures = write_pictures(args.out.with_suffix(""), results, seeds, args.runs, test_towns)
    encode_ms = {variant: encode_times(args.runs / variant, dataset) for variant, spec in VARIANTS.items()
                 if spec.stages != ("image",) and variant in results}
    write_report(args.out, results, fits, seeds, args.runs, command, synth_s, missing, args.preset, pictures, sections,
                 encode_ms)
    print(f"wrote {args.out}")
    return 0
