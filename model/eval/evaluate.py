"""Evaluation of a trained run: 2D-3D, 3D-2D, 2D-2D and 3D-3D retrieval with Recall@N and Recall@1%.

Descriptors are computed once per run and modality with the trained networks (images: stage 1; clouds: stage 3)
and cached as RUN/eval/descriptors/DATASET_KEY/RUN_NAME.MODALITY.CHECKPOINT_HASH.npy: the checkpoint's hash makes
retraining invalidate them, and the dataset key (a hash of the header, every sample, and each image's and cloud's
size and modification time) keeps datasets whose runs share names (every synthetic town has run00, run01, ...)
apart, and notices a samples.csv or a file changed in place. Files are written whole or not at all. Every ordered
pair of different runs is evaluated (queries: the query run's samples inside the test regions; database: the
whole database run) and averaged, per mode and per condition pair (model/eval/recall.py holds the conventions).
An artifact folder of `vxp export` is evaluated through its exported encoders instead (model/eval/artifacts.py;
not cached). Outputs: RUN/eval/results.json, results.md, recall_at_k.png, and one retrievals-on-trajectory PNG per mode.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from common.fsio import atomic_file
from model.data.format import PlaceDataset, read_dataset
from model.data.loading import ImageCache, cloud_tensor
from model.device import DEVICE_HELP, resolve_device
from model.errors import VxpError
from model.eval.artifacts import artifact_descriptors, is_artifact_folder
from model.eval.plots import plot_pair_on_trajectory, plot_recall_curves
from model.eval.recall import (
    QUERY_SETS,
    Evaluation,
    RunSamples,
    evaluate_run_pairs,
    markdown_tables,
    write_results_json,
    write_results_markdown,
)
from model.nets.loaders import (
    GLOBAL_STAGE,
    IMAGE_STAGE,
    checkpoint_path,
    load_cloud_network,
    load_image_network,
    run_dataset,
)

# mode -> (query modality, database modality)
MODES: dict[str, tuple[str, str]] = {
    "2D-3D": ("image", "cloud"),
    "3D-2D": ("cloud", "image"),
    "2D-2D": ("image", "image"),
    "3D-3D": ("cloud", "cloud"),
}
STAGES = {"image": IMAGE_STAGE, "cloud": GLOBAL_STAGE}  # the stage whose checkpoint encodes each modality


def _file_hash(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]


def _dataset_key(dataset: PlaceDataset) -> str:
    """A hash of what a dataset's descriptors depend on: the header, the samples in order (ids, positions, file
    paths: samples.csv) and the size and modification time of each image and cloud, so that one replaced in
    place is noticed at the cost of a stat per file (hashing the files' bytes would read the whole dataset)."""
    digest = hashlib.sha256(repr(dataset.header).encode())
    for s in dataset.samples:
        stats = [(st.st_size, st.st_mtime_ns) for st in (s.image.stat(), s.cloud.stat())]
        digest.update(f"{s!r} {stats}\n".encode())
    return digest.hexdigest()[:16]


def _image_encoder(
    run_dir: Path, dataset: PlaceDataset, device: torch.device, batch_size: int = 32
) -> Callable[[np.ndarray], np.ndarray]:
    net, cfg = load_image_network(run_dir)
    net.to(device)

    def encode(indices: np.ndarray) -> np.ndarray:
        cache = ImageCache(dataset, indices, cfg.image_width, cfg.image_height, progress=False)
        out = []
        with torch.no_grad():
            for start in range(0, len(indices), batch_size):
                batch = cache.batch(indices[start : start + batch_size]).to(device, non_blocking=True)
                out.append(net(batch)[1].cpu().numpy())
        return np.concatenate(out)

    return encode


def _cloud_encoder(
    run_dir: Path, dataset: PlaceDataset, device: torch.device, batch_size: int = 8
) -> Callable[[np.ndarray], np.ndarray]:
    net = load_cloud_network(checkpoint_path(run_dir, GLOBAL_STAGE)).to(device)

    def encode(indices: np.ndarray) -> np.ndarray:
        out = []
        with torch.no_grad():
            for start in range(0, len(indices), batch_size):
                clouds = [cloud_tensor(dataset, i).to(device, non_blocking=True)
                          for i in indices[start : start + batch_size]]
                out.append(net(clouds).cpu().numpy())
        return np.concatenate(out)

    return encode


def run_descriptors(
    run_dir: Path, dataset: PlaceDataset, modality: str, progress: bool = True, device: torch.device | str = "cpu"
) -> dict[str, np.ndarray]:
    """Per run of the dataset, one descriptor row per sample (in the run's sample order), cached on disk."""
    stage = STAGES[modality]
    checkpoint = checkpoint_path(run_dir, stage)
    if not checkpoint.is_file():
        raise VxpError(f"{checkpoint}: missing; train stage '{stage}' of this run first")
    cache_dir = Path(run_dir) / "eval" / "descriptors" / _dataset_key(dataset)
    cache_dir.mkdir(parents=True, exist_ok=True)
    key = _file_hash(checkpoint)
    encoder = None
    result = {}
    for run in tqdm(dataset.runs, desc=f"{modality} descriptors", unit="run", disable=not progress):
        path = cache_dir / f"{run}.{modality}.{key}.npy"
        if not path.is_file():
            if encoder is None:
                make_encoder = _image_encoder if modality == "image" else _cloud_encoder
                encoder = make_encoder(run_dir, dataset, torch.device(device))
            descriptors = encoder(dataset.run_indices(run)).astype(np.float32)
            with atomic_file(path) as fh:  # an interrupted eval leaves no truncated .npy to be read later
                np.save(fh, descriptors)
        result[run] = np.load(path)
    return result


def evaluate_run(
    run_dir: Path, dataset: PlaceDataset, modes: list[str] | None = None, out_dir: Path | None = None,
    progress: bool = True, device: torch.device | str = "cpu", queries: str = "test-regions",
    image_encoder: str = "fp32",
) -> dict[str, Evaluation]:
    """Evaluate the given modes (default: all four) and write the JSON, markdown and plots. `queries`: the
    samples in the test regions, or "all" of them (a town held out of training). `image_encoder`: which image
    encoder of an artifact folder (fp32 or a shipped variant)."""
    modes = list(MODES) if modes is None else modes
    unknown = [m for m in modes if m not in MODES]
    if unknown:
        raise VxpError(f"unknown mode(s) {', '.join(unknown)}; choose from {', '.join(MODES)}")
    out_dir = Path(run_dir) / "eval" if out_dir is None else Path(out_dir)
    runs = {run: RunSamples.from_dataset(dataset, run, queries) for run in dataset.runs}
    modalities = sorted({x for mode in modes for x in MODES[mode]})
    if is_artifact_folder(run_dir):  # a shipped model: its exported encoders, as the service runs them
        descriptors = {m: artifact_descriptors(run_dir, dataset, m, progress, image_encoder=image_encoder)
                       for m in modalities}
    else:
        descriptors = {m: run_descriptors(run_dir, dataset, m, progress, device) for m in modalities}
    out_dir.mkdir(parents=True, exist_ok=True)  # after the descriptors: a run with no checkpoint gets no output folder
    results = {}
    for mode in modes:
        query, database = MODES[mode]
        results[mode] = evaluate_run_pairs(
            descriptors[query], descriptors[database], runs, dataset.header.eval, progress=progress,
            pairs=dataset.header.eval_pairs,
        )
        first = next((p for p in results[mode].pairs if p.recall.num_evaluated), None)
        if first is not None:
            plot_pair_on_trajectory(first, runs, out_dir / f"retrievals_{mode}.png")
    meta = {"run": str(Path(run_dir).resolve()), "dataset": dataset.header.name,
            "eval_thresholds": str(dataset.header.eval), "queries": queries}
    write_results_json(results, out_dir / "results.json", meta)
    write_results_markdown(results, out_dir / "results.md")
    plot_recall_curves({m: r.mean.recall_at for m, r in results.items()}, out_dir / "recall_at_k.png",
                       title=f"Recall@K: {Path(run_dir).name}")
    return results


def add_arguments(parser) -> None:
    parser.add_argument("run", type=Path, help="a trained run folder, or an artifact folder of `vxp export` (then"
                        " --dataset is needed)")
    parser.add_argument("--dataset", type=Path, help="place dataset to evaluate on (default: the run's own)")
    parser.add_argument("--modes", nargs="+", default=list(MODES), choices=list(MODES), help="retrieval modes")
    parser.add_argument("--queries", choices=QUERY_SETS, default="test-regions",
                        help="which samples are queries: those in the test regions (default), or all (a dataset that"
                        " training never saw, such as a held-out town)")
    parser.add_argument("--image-encoder", default="fp32", metavar="NAME",
                        help="an artifact folder's image encoder: fp32 (default) or a variant it ships (int8-dynamic,"
                        " int8-static), to check one on your own dataset")
    parser.add_argument("--out", type=Path, help="output folder (default RUN/eval)")
    parser.add_argument("--device", default="auto", help=f"where to compute the descriptors: {DEVICE_HELP}")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def run(args) -> int:
    if args.dataset is None and is_artifact_folder(args.run):
        raise VxpError(f"{args.run} is an artifact folder: give the dataset to evaluate it on with --dataset")
    if args.image_encoder != "fp32" and not is_artifact_folder(args.run):
        raise VxpError(f"--image-encoder {args.image_encoder}: a run folder has one image network; pass an artifact"
                       " folder of `vxp export` to evaluate its variants")
    dataset = read_dataset(args.dataset if args.dataset is not None else run_dataset(args.run))
    device = resolve_device(args.device)
    results = evaluate_run(args.run, dataset, args.modes, args.out, progress=not args.quiet, device=device,
                           queries=args.queries, image_encoder=args.image_encoder)
    print(markdown_tables(results))
    return 0
