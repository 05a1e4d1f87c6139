"""Faster forms of the image encoder: ONNX Runtime int8 quantisations of image_encoder.onnx, shipped in the artifact
folder beside it only where they pass the bar on the run's own data and the exporting machine (docs/artifacts.md).

- int8-dynamic: MatMul / Gemm weights in int8, activations quantised per call. Conv stays fp32: per-tensor
  ConvInteger wrecks MobileNet's depthwise layers (benchmarks/encoders.md).
- int8-static: QDQ with Conv included, per-channel int8 weights, uint8 activations whose ranges are calibrated
  (min-max) on CALIBRATION_IMAGES training images.
bf16 is no candidate: onnxruntime's CPU provider has no bf16 MatMul kernel (vxp bench encoders times eager bf16).

The bar: at least MIN_SPEEDUP times fp32's median batch-1 latency on this machine (the two timed alternately, with
the service's thread settings), and no R@1 of 2D-3D, 3D-2D or 2D-2D more than MAX_RECALL_CHANGE points from fp32's
on the run's dataset (its evaluation protocol, the queries of its test regions). The variant's descriptors are
scored as the service mixes them: variant image descriptors against the cloud encoder's, and against fp32 image
descriptors for 2D-2D (a map filled before the switch), so a variant is the same model and keeps its model hash.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from common.host import cpu_model
from export.artifacts import IMAGE_FILE, IMAGE_INPUT, IMAGE_OUTPUT, cosine, onnx_session, sha256_of
from model.data.format import PlaceDataset
from model.data.geometry import train_test_split
from model.data.loading import ImageCache
from model.data.subsample import evenly
from model.errors import VxpError
from model.eval.recall import RunSamples, evaluate_run_pairs

CANDIDATES = ("int8-dynamic", "int8-static")
MIN_SPEEDUP = 1.3  # x fp32's median latency
MAX_RECALL_CHANGE = 0.5  # points of R@1, in every mode
CALIBRATION_IMAGES = 64
RECALL_MODES = {"2D-3D": ("variant", "cloud"), "3D-2D": ("cloud", "variant"), "2D-2D": ("variant", "fp32")}
BATCH = 32  # images per ONNX call when describing the dataset
# R@1 is scored on at most this many samples of each run, spread evenly along it: a paper-size image encoder takes
# hundreds of ms per image on a CPU, and each candidate describes every scored image once more.
SAMPLES_PER_RUN = 1000


def variant_file(name: str) -> str:
    return IMAGE_FILE.replace(".onnx", f".{name}.onnx")


def quantize_dynamic(source: Path, out: Path, weight_type: str = "int8") -> Path:
    """Dynamic int8 of the MatMul / Gemm weights (`weight_type` int8 or uint8); activations uint8 per call."""
    from onnxruntime import quantization

    weights = quantization.QuantType.QUInt8 if weight_type == "uint8" else quantization.QuantType.QInt8
    with _preprocessed(source, out) as prepared:
        quantization.quantize_dynamic(str(prepared), str(out), weight_type=weights,
                                      op_types_to_quantize=["MatMul", "Gemm"])
    return out


def quantize_static(source: Path, out: Path, calibration: np.ndarray) -> Path:
    """Static int8 in QDQ form, Conv included, calibrated on `calibration` (uint8 N x H x W x 3 images)."""
    from onnxruntime import quantization

    class Images(quantization.CalibrationDataReader):
        def __init__(self) -> None:
            self.batches = iter(calibration[i : i + 1] for i in range(len(calibration)))

        def get_next(self) -> dict[str, np.ndarray] | None:
            batch = next(self.batches, None)
            return None if batch is None else {IMAGE_INPUT: batch}

    with _preprocessed(source, out) as prepared:
        quantization.quantize_static(str(prepared), str(out), Images(), quant_format=quantization.QuantFormat.QDQ,
                                     activation_type=quantization.QuantType.QUInt8,
                                     weight_type=quantization.QuantType.QInt8, per_channel=True)
    return out


@contextmanager
def _preprocessed(source: Path, out: Path) -> Iterator[Path]:
    """onnxruntime's pre-processing for quantisation (shape inference, graph optimisation), in a file beside `out`
    that is removed afterwards."""
    from onnxruntime.quantization.shape_inference import quant_pre_process

    prepared = out.with_suffix(".prepared.onnx")
    try:
        quant_pre_process(str(source), str(prepared))
        yield prepared
    finally:
        prepared.unlink(missing_ok=True)


def calibration_images(dataset: PlaceDataset, width: int, height: int, count: int = CALIBRATION_IMAGES) -> np.ndarray:
    """`count` training-split images spread over the split, at the encoder's input size."""
    train, _ = train_test_split(dataset)
    if len(train) == 0:
        raise VxpError("the dataset has no training-split sample to calibrate int8-static on")
    return ImageCache(dataset, train[evenly(len(train), count)], width, height, progress=False).images


def write_variant(name: str, source: Path, out: Path, dataset: PlaceDataset, width: int, height: int) -> Path:
    if name == "int8-dynamic":
        return quantize_dynamic(source, out)
    if name == "int8-static":
        return quantize_static(source, out, calibration_images(dataset, width, height))
    raise ValueError(f"unknown image encoder variant {name!r}")


def describe(sess, images: np.ndarray) -> np.ndarray:
    return np.concatenate([sess.run([IMAGE_OUTPUT], {IMAGE_INPUT: images[i : i + BATCH]})[0]
                           for i in range(0, len(images), BATCH)]).astype(np.float32)


# The measurement the bar's speed-up comes from: (ONNX sessions, fp32 first; the probe image) -> each one's median
# batch-1 ms. Export times the sessions (median_latencies); tests give it figures, so no verdict rests on their speed.
Timer = Callable[[list, np.ndarray], list[float]]


def median_latencies(sessions: list, image: np.ndarray, rounds: int = 6, calls: int = 5) -> list[float]:
    """Median ms of one batch-1 call per session, the sessions timed in turn `rounds` times, `calls` calls each, so
    that the machine's drift falls on all of them alike."""
    feed = {IMAGE_INPUT: image[None]}
    for sess in sessions:
        sess.run([IMAGE_OUTPUT], feed)  # warm-up
    times: list[list[float]] = [[] for _ in sessions]
    for _ in range(rounds):
        for sess, out in zip(sessions, times):
            for _ in range(calls):
                start = time.perf_counter()
                sess.run([IMAGE_OUTPUT], feed)
                out.append((time.perf_counter() - start) * 1e3)
    return [float(np.median(t)) for t in times]


@dataclass(frozen=True)
class VariantCheck:
    name: str
    fp32_ms: float
    ms: float
    min_cosine: float  # against fp32, over the dataset's images
    recall_at_1: dict[str, tuple[float, float]]  # mode -> (fp32, variant), percent

    @property
    def speedup(self) -> float:
        return self.fp32_ms / self.ms

    @property
    def recall_change(self) -> float:
        """The largest change of R@1 over the modes, in points."""
        return max(abs(v - f) for f, v in self.recall_at_1.values())

    def refusal(self, min_speedup: float, max_recall_change: float) -> str | None:
        """Why the variant is not shipped, or None when it passes the bar."""
        reasons = []
        if not self.speedup >= min_speedup:
            reasons.append(f"{self.speedup:.2f}x fp32 (< {min_speedup:g}x)")
        if not self.recall_change <= max_recall_change:  # NaN fails too
            reasons.append(f"R@1 changes by {self.recall_change:.2f} points (> {max_recall_change:g})")
        return "; ".join(reasons) or None

    def entry(self) -> dict[str, object]:
        return {
            "speedup": round(self.speedup, 2), "ms": round(self.ms, 3), "fp32_ms": round(self.fp32_ms, 3),
            "min_cosine": round(self.min_cosine, 6), "recall_change": round(self.recall_change, 2),
            "recall_at_1": {mode: [round(f, 2), round(v, 2)] for mode, (f, v) in self.recall_at_1.items()},
        }


def check_variants(
    folder: Path, names: list[str], dataset: PlaceDataset, width: int, height: int,
    clouds: dict[str, np.ndarray], threads: int, samples_per_run: int = SAMPLES_PER_RUN, progress: bool = True,
    timer: Timer | None = None,
) -> tuple[list[VariantCheck], dict[str, int]]:
    """Write each variant of folder/IMAGE_FILE into `folder` and measure it against fp32; also returns the queries
    each mode's R@1 was scored on. `clouds`: per run of the dataset, the cloud encoder's descriptors (one row per
    sample, in the run's order). `timer`: where the latencies come from (default median_latencies, on this
    machine). The images are read one run at a time and described by every encoder, so memory holds one run's
    images."""
    kept = {run: evenly(len(dataset.run_indices(run)), samples_per_run) for run in dataset.runs}
    runs = {run: dataclasses.replace(samples, positions=samples.positions[kept[run]], yaws=samples.yaws[kept[run]],
                                     times_s=samples.times_s[kept[run]], is_query=samples.is_query[kept[run]])
            for run, samples in ((run, RunSamples.from_dataset(dataset, run)) for run in dataset.runs)}
    clouds = {run: np.asarray(clouds[run])[kept[run]] for run in dataset.runs}

    queries: dict[str, int] = {}

    def recall_at_1(query: dict[str, np.ndarray], database: dict[str, np.ndarray], mode: str) -> float:
        evaluation = evaluate_run_pairs(query, database, runs, dataset.header.eval, progress=False,
                                        pairs=dataset.header.eval_pairs)
        queries[mode] = evaluation.mean.num_evaluated
        return float(evaluation.mean.recall_at[0])

    paths = {name: write_variant(name, folder / IMAGE_FILE, folder / variant_file(name), dataset, width, height)
             for name in tqdm(names, desc="image encoder variants", unit="variant", disable=not progress, leave=False)}
    sessions = {"fp32": onnx_session(folder / IMAGE_FILE, threads, spinning=False),
                **{name: onnx_session(path, threads, spinning=False) for name, path in paths.items()}}
    described: dict[str, dict[str, np.ndarray]] = {key: {} for key in sessions}
    probe = None  # the image the latencies are timed on
    for run in tqdm(dataset.runs, desc="image descriptors", unit="run", disable=not progress, leave=False):
        images = ImageCache(dataset, dataset.run_indices(run)[kept[run]], width, height, progress=False).images
        for key, sess in sessions.items():
            described[key][run] = describe(sess, images)
        if probe is None and len(images):
            probe = images[0].copy()
    if probe is None:
        raise VxpError("the run's dataset has no image to judge the image encoder variants on")

    def table(side: str, variant: str) -> dict[str, np.ndarray]:
        return clouds if side == "cloud" else described[variant if side == "variant" else "fp32"]

    def recall(mode: str, variant: str) -> float:
        query, database = RECALL_MODES[mode]
        return recall_at_1(table(query, variant), table(database, variant), mode)

    try:
        reference = {mode: recall(mode, "fp32") for mode in RECALL_MODES}
    except VxpError as err:
        raise VxpError(f"the image encoder variants are judged by R@1 on the run's dataset, which cannot be"
                       f" measured here ({err}); pass --variants none to export fp32 alone") from None
    latencies = dict(zip(sessions, (timer or median_latencies)(list(sessions.values()), probe)))
    checks = []
    for name in names:
        agreement = min(float(cosine(described[name][run], described["fp32"][run]).min())
                        for run in dataset.runs if len(described[name][run]))
        figures = {mode: (reference[mode], recall(mode, name)) for mode in RECALL_MODES}
        checks.append(VariantCheck(name, latencies["fp32"], latencies[name], agreement, figures))
    return checks, queries


def variants_entry(folder: Path, checks: list[VariantCheck], queries: dict[str, int], min_speedup: float,
                   max_recall_change: float, threads: int,
                   samples_per_run: int) -> tuple[dict[str, object], dict[str, object]]:
    """The manifest's image_encoder.variants (the shipped ones: file, sha256 and their figures) and variant_checks
    (the bar, the machine, what R@1 was scored on, every candidate's figures and verdict). Files of refused
    variants are deleted."""
    shipped: dict[str, object] = {}
    tried: dict[str, object] = {}
    for check in checks:
        path = folder / variant_file(check.name)
        refusal = check.refusal(min_speedup, max_recall_change)
        tried[check.name] = {**check.entry(), "shipped": refusal is None, **({"refused": refusal} if refusal else {})}
        if refusal is None:
            shipped[check.name] = {"file": path.name, "sha256": sha256_of(path), **check.entry()}
        else:
            path.unlink()
    bar = {"min_speedup": min_speedup, "max_recall_change": max_recall_change, "threads": threads,
           "machine": cpu_model(), "samples_per_run": samples_per_run, "queries": queries, "candidates": tried}
    return shipped, bar
