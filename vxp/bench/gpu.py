"""`vxp bench gpu`: a check of a GPU machine with the paper-size networks, written to benchmarks/gpu.md.

It times, on one device (a CUDA GPU, or the CPU):
- one training step of each stage with the paper preset (model/presets/paper.yaml: ViT-S/8 at 224 x 224, the
  paper's voxel stack) in the stage's two halves: its input pipeline's work for a batch on the CPU (augmentation,
  cloud reads, voxelisation), and its step on a prepared batch (copies to the device, forward under
  `model.train.autocast`, loss, backward, Adam update); stage 1 is the image network on a positive-pair
  batch, stages 2 and 3 the cloud network (torch sparse backend) with the frozen image network as teacher; fp32,
  bf16 autocast where the device runs bf16 natively, and fp16 autocast on CUDA (--fp16; through fit's gradient
  scaler, torch.amp.GradScaler);
- (not timed) the precision parity of each timed low precision (bf16, fp16) against fp32, per stage, on one
  prepared batch with the same weights: the relative L2 error of the stage's output (image descriptors; the cloud
  network's projected features; its descriptors) and the lowest cosine between a parameter's two gradients of the
  stage's loss (vxp/bench/training.py `parity`), fp16's computed with a scaled loss and unscaled as GradScaler does;
- the eval encoders: eager image and cloud networks in eval mode at evaluation's batch sizes;
- the exported cloud encoder: written by export/artifacts.py's `export_cloud_encoder` (TorchScript), loaded onto
  the device, one scan per call as the service calls it;
- the ViT-S/8 image encoder, eager, fp32 and bf16, one image per call and a batch;
and compares the one-sample latencies with the paper's 7 ms per image and 18 ms per scan (RTX 3080).

Weights are random (no DINO checkpoint: image.pretrained stays null); speed does not depend on them. Each figure
is the median of --steps calls after --warmup calls, with torch.cuda.synchronize before and after each call; peak
memory is torch.cuda.max_memory_allocated over the timed calls (weights, gradients and optimiser state included).
A measurement or parity that fails (out of memory, a kernel missing on this GPU) is reported as failed and the
command exits 1 after writing the rest.

Nothing is imported that the GPU machines lack: they have no open3d, faiss, spconv or laspy (tests/bench/test_gpu.py
checks this), so neither model.synth nor service is imported here, and spconv is only looked for.
"""

from __future__ import annotations

import argparse
import importlib.util
import shlex
import statistics
import sys
import tempfile
import time
import traceback
from collections.abc import Callable, Iterable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from common.report import command, table, write_report
from export.artifacts import export_cloud_encoder
from model.data.format import HEADER_NAME, PlaceDataset, read_dataset
from model.data.geometry import train_test_split
from model.data.loading import ImageCache, cloud_tensor
from model.data.pipeline import batch_generator
from model.data.subsample import evenly
from model.device import DEVICE_HELP, resolve_device
from model.nets.cloud_network import CloudNetwork
from model.nets.image_network import build_image_network
from model.train import (
    PRECISIONS,
    PositivePairBatchSampler,
    RunConfig,
    adam_with_step_decay,
    autocast,
    global_forward,
    gradient_scaler,
    image_forward,
    local_forward,
    new_run_config,
    optimizer_step,
    prepare_global_batch,
    prepare_image_batch,
    prepare_local_batch,
    shuffled_batches,
    training_positives,
)
from vxp.bench import machine
from vxp.bench.training import NEGLIGIBLE, output_and_gradients, parity

PAPER_MS = {"image": 7.0, "scan": 18.0}  # the paper's inference time per image / per scan, on an RTX 3080


@dataclass(frozen=True)
class Batches:
    """Samples per call: stage 1's starting batch, stages 2/3's batch, and evaluation's batches."""

    stage1: int
    stage23: int
    eval_images: int
    eval_clouds: int


EVAL_IMAGES, EVAL_CLOUDS = 32, 8  # model/eval/evaluate.py's encoder batch sizes
# TorchScript's profiling executor specialises (and on CUDA fuses) its graph over the first calls, a few per
# input shape, and every scan has its own point count: its warm-up is this many times --warmup.
SCRIPT_WARMUP = 5
SMALL = Batches(stage1=4, stage23=2, eval_images=2, eval_clouds=2)  # --small: a CPU check, not the paper's batches
LOSS_SCALE = 2.0**16  # fp16 parity's first loss scale: torch.amp.GradScaler's initial scale
PARITY_BATCHES = 8  # parity looks this far (or over the timed batches) for a batch whose loss has a gradient


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", type=Path, default=Path("data/gpu-town"),
                        help="small place dataset (benchmarks/gpu.sh says how to generate it)")
    parser.add_argument("--device", default="auto", help=f"where to time: {DEVICE_HELP}")
    parser.add_argument("--steps", type=int, default=5, help="timed calls per measurement (the median is reported)")
    parser.add_argument("--warmup", type=int, default=2, help="untimed calls before them")
    parser.add_argument("--bf16", choices=("auto", "on", "off"), default="auto",
                        help="time bf16 autocast too: auto = where the device runs bf16 natively")
    parser.add_argument("--fp16", choices=("auto", "on", "off"), default="auto",
                        help="time fp16 autocast training steps too: auto = on CUDA (a CPU emulates fp16)")
    parser.add_argument("--small", action="store_true",
                        help=f"small batches ({SMALL.stage1} images, {SMALL.stage23} scans per step), for a CPU check")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a paper-preset value (a test-only shrink, e.g. image.image_width=64)")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/gpu.md"), help="report to write")
    parser.add_argument("--quiet", action="store_true", help="no progress lines")


@dataclass(frozen=True)
class Result:
    seconds: float | None = None  # median per call
    peak_bytes: int | None = None  # CUDA only
    error: str | None = None


class Timer:
    """Runs measurements on one device: warm-up, timed calls between synchronisations, peak memory."""

    def __init__(self, device: torch.device, warmup: int, steps: int, quiet: bool):
        self.device, self.warmup, self.steps, self.quiet = device, warmup, steps, quiet
        self.failed = False

    def sync(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)

    def measure(self, name: str, call: Callable[[int], object], warmup: int | None = None) -> Result:
        """call(k) for k = 0, 1, ...: the median of the timed calls, or the error that stopped them."""
        warmup = self.warmup if warmup is None else warmup
        if not self.quiet:
            print(f"timing {name}", file=sys.stderr, flush=True)
        try:
            for k in range(warmup):
                call(k)
            self.sync()
            if self.device.type == "cuda":
                torch.cuda.reset_peak_memory_stats(self.device)
            times = []
            for k in range(warmup, warmup + self.steps):
                self.sync()
                start = time.perf_counter()
                call(k)
                self.sync()
                times.append(time.perf_counter() - start)
            peak = torch.cuda.max_memory_allocated(self.device) if self.device.type == "cuda" else None
            return Result(statistics.median(times), peak)
        except Exception as err:  # noqa: BLE001 - one failed measurement must not lose the others
            traceback.print_exc()
            self.failed = True
            if self.device.type == "cuda":
                torch.cuda.empty_cache()
            return Result(error=error_text(err))


def error_text(err: Exception) -> str:
    """An error's type and first line, for a report."""
    lines = str(err).splitlines()
    return f"{type(err).__name__}: {lines[0] if lines else ''}"[:200]


def bf16_supported(device: torch.device) -> bool:
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    return torch.cpu._is_avx512_bf16_supported()


def cycle(indices: np.ndarray, size: int, k: int) -> list[int]:
    """The k-th batch of `size` samples, walking `indices` round and round."""
    return [int(indices[(k * size + j) % len(indices)]) for j in range(size)]


@dataclass(frozen=True)
class StageTiming:
    prepare: Result  # the input pipeline's work for one batch, on the CPU
    step: Result  # the step on a prepared batch: copies to the device, forward, loss, backward, Adam update


@dataclass(frozen=True)
class Parity:
    """A low precision against fp32 on one batch with the same weights (vxp/bench/training.py `parity`)."""

    relative_error: float | None = None  # of the stage's output
    cosine: float | None = None  # lowest over parameters, between the two gradients
    compared: int | None = None  # parameters the cosine is over
    parameters: int | None = None  # the network's
    loss_scale: float | None = None  # fp16: the scale its gradients were computed with
    error: str | None = None
    note: str | None = None  # why there is no figure, when nothing failed


def time_stage(
    timer: Timer, name: str, batches: list, load: Callable, step: Callable, precisions: list[str],
    net: torch.nn.Module, forward: Callable,
) -> tuple[dict[str, StageTiming], dict[str, Parity]]:
    """precision -> timings of load(position, batch), and of step(prepared batch, precision) on batches prepared
    ahead (pinned on CUDA, as the pipeline's DataLoader pins them); and low precision -> its parity against fp32
    on a prepared batch, before the timed steps (stage_parity; forward(batch, precision) -> (output, loss))."""
    low = [precision for precision in precisions if precision != "fp32"]
    prepare = timer.measure(f"stage {name} input", lambda k: load(k, batches[k % len(batches)]))
    if prepare.error is not None:  # no batch to step on
        return ({precision: StageTiming(prepare, prepare) for precision in precisions},
                {p: Parity(error=f"stage {name} {p} parity: no batch (the stage's input failed)") for p in low})
    ready = [pin(load(k, batch), timer.device) for k, batch in enumerate(batches[: timer.warmup + timer.steps])]
    candidates = (ready[k] if k < len(ready) else pin(load(k, batches[k]), timer.device)
                  for k in range(min(len(batches), max(len(ready), PARITY_BATCHES))))
    parities = stage_parity(timer, name, net, forward, candidates, low)
    return {
        precision: StageTiming(prepare, timer.measure(f"stage {name} {precision}",
                                                      lambda k, p=precision: step(ready[k % len(ready)], p)))
        for precision in precisions
    }, parities


def stage_parity(
    timer: Timer, name: str, net: torch.nn.Module, forward: Callable, batches: Iterable, precisions: list[str]
) -> dict[str, Parity]:
    """precision -> its output and gradients against fp32's (forward(batch, precision) -> (output, loss)) on the
    first of `batches` (prepared) whose fp32 loss has a gradient (stage 1's triplet loss has none on a batch without a
    triplet). fp16's loss is scaled as torch.amp.GradScaler scales it (LOSS_SCALE, halved while a gradient is not
    finite) and its gradients unscaled."""
    if not precisions:
        return {}
    if not timer.quiet:
        print(f"parity stage {name}", file=sys.stderr, flush=True)
    scales: dict[str, float] = {}

    def forward_backward(batch, precision: str) -> torch.Tensor:
        scale = LOSS_SCALE if precision == "fp16" else 1.0
        while True:
            net.zero_grad(set_to_none=True)
            output, loss = forward(batch, precision)
            (loss * scale).backward()
            grads = [p.grad for p in net.parameters() if p.grad is not None]
            if scale <= 1.0 or not bool(torch.isfinite(loss)) or all(bool(torch.isfinite(g).all()) for g in grads):
                break  # finite, or no smaller scale can help
            scale /= 2  # GradScaler's backoff: the step is skipped and the scale halved
        if precision == "fp16":
            for g in grads:
                g.div_(scale)
            scales[precision] = scale
        return output

    def attempt(call: Callable[[], object]) -> tuple[object, str | None]:
        try:
            return call(), None
        except Exception as err:  # noqa: BLE001 - reported like a failed measurement
            traceback.print_exc()
            timer.failed = True
            net.zero_grad(set_to_none=True)
            release(timer.device)
            return None, error_text(err)

    chosen, reference, failure, tried = None, None, None, 0
    for batch in batches:
        tried += 1  # counted here: `batches` may be a generator, so the note cannot take its len
        reference, failure = attempt(
            lambda b=batch: output_and_gradients(net, lambda p: forward_backward(b, p), "fp32"))
        if failure is not None or any(g is not None and bool(g.any()) for g in reference[1]):
            chosen = batch
            break
    if chosen is None:
        note = f"stage {name}: the fp32 loss has no gradient on any of the first {tried} batches"
        return {precision: Parity(note=note) for precision in precisions}
    results = {}
    for precision in precisions:
        if failure is None:
            measured, error = attempt(lambda p=precision: parity(
                reference, output_and_gradients(net, lambda q: forward_backward(chosen, q), p)))
        else:
            measured, error = None, failure
        if measured is None:
            results[precision] = Parity(error=f"stage {name} {precision} parity: {error}")
        else:
            relative_error, cosine, compared = measured
            results[precision] = Parity(relative_error, cosine, compared, len(list(net.parameters())),
                                        scales.get(precision))
    return results


def image_stage_steps(
    timer: Timer, cfg: RunConfig, dataset: PlaceDataset, images: ImageCache, batch_size: int, precisions: list[str]
) -> dict[str, StageTiming]:
    """Stage 1 (model/train/image_stage.py): augmented positive-pair batches and their masks; the channels-last
    image network, batch-hard triplet loss."""
    device = timer.device
    train_idx, _ = train_test_split(dataset)
    expansion = replace(cfg.train_image.batch, start=batch_size, maximum=max(batch_size, cfg.train_image.batch.maximum))
    sampler = PositivePairBatchSampler(training_positives(dataset, train_idx), expansion, cfg.seed, train_idx)
    epochs = max(1, -(-(timer.warmup + timer.steps) // len(sampler)))  # enough batches for every call
    batches = full([batch for _ in range(epochs) for batch in sampler], batch_size)
    torch.manual_seed(cfg.seed)
    net = build_image_network(cfg.image).to(device, memory_format=torch.channels_last).train()
    optimizer, _ = adam_with_step_decay(net.parameters(), cfg.train_image)
    scalers = grad_scalers(device)

    def load(position: int, batch: list[int]) -> tuple[torch.Tensor, ...]:
        return prepare_image_batch(
            dataset, images, cfg.train_image.augment, batch_generator(cfg.seed, 0, position), batch
        )

    def forward(batch: tuple[torch.Tensor, ...], precision: str) -> tuple[torch.Tensor, torch.Tensor]:
        descriptors, loss, _ = image_forward(net, batch, cfg.train_image.margin, precision, device)
        return descriptors, loss

    def step(batch: tuple[torch.Tensor, ...], precision: str) -> None:
        update(optimizer, forward(batch, precision)[1], scalers[precision])

    return time_stage(timer, "1", batches, load, step, precisions, net, forward)


def cloud_stage_steps(
    timer: Timer, cfg: RunConfig, dataset: PlaceDataset, images: ImageCache, batch_size: int, precisions: list[str]
) -> tuple[tuple[dict[str, StageTiming], dict[str, Parity]], tuple[dict[str, StageTiming], dict[str, Parity]]]:
    """Stages 2 and 3 (model/train/local_stage.py, global_stage.py) on one cloud network (torch sparse backend),
    the frozen image network as teacher."""
    device = timer.device
    train_idx, _ = train_test_split(dataset)
    batches = full(shuffled_batches(train_idx, batch_size, cfg.seed, 0), batch_size)
    teacher = build_image_network(cfg.image).to(device).eval().requires_grad_(False)
    torch.manual_seed(cfg.seed)
    net = CloudNetwork(dataset.header.calibration, cfg.cloud, "torch").to(device).train()

    # Stage 2: images and voxelised clouds; the teacher's local map, the encoder under autocast, the local loss.
    local_optimizer, _ = adam_with_step_decay(net.parameters(), cfg.train_local)
    local_scalers = grad_scalers(device)

    def local_load(position: int, batch: np.ndarray) -> tuple:
        return prepare_local_batch(
            dataset, images, net, cfg.train_local.augment, batch_generator(cfg.seed, 0, position), batch
        )

    def local_output(batch: tuple, precision: str) -> tuple[torch.Tensor, torch.Tensor]:
        projected, loss = local_forward(net, teacher, batch, precision, device)
        return projected.features, loss

    def local_step(batch: tuple, precision: str) -> None:
        update(local_optimizer, local_output(batch, precision)[1], local_scalers[precision])

    # Stage 3: pairs jointly augmented (rigid motion, mirror) and voxelised; the teacher's descriptor, the encoder
    # under autocast, GeM + head, the global loss.
    global_optimizer, _ = adam_with_step_decay(net.parameters(), cfg.train_global)
    global_scalers = grad_scalers(device)
    augment = cfg.train_global.augment

    def global_load(position: int, batch: np.ndarray) -> tuple:
        return prepare_global_batch(dataset, images, net, augment, batch_generator(cfg.seed, 0, position), batch)

    def global_output(batch: tuple, precision: str) -> tuple[torch.Tensor, torch.Tensor]:
        return global_forward(net, teacher, batch, precision, device)

    def global_step(batch: tuple, precision: str) -> None:
        update(global_optimizer, global_output(batch, precision)[1], global_scalers[precision])

    return (time_stage(timer, "2", batches, local_load, local_step, precisions, net, local_output),
            time_stage(timer, "3", batches, global_load, global_step, precisions, net, global_output))


def full(batches: list, size: int) -> list:
    """The batches of the full size (an epoch's last one may be smaller), or all when none is."""
    return [b for b in batches if len(b) == size] or list(batches)


def grad_scalers(device: torch.device) -> dict[str, torch.amp.GradScaler]:
    """precision -> fit's gradient scaler for it (model/train/runner.py)."""
    return {precision: gradient_scaler(precision, device) for precision in PRECISIONS}


def update(optimizer: torch.optim.Optimizer, loss: torch.Tensor, scaler: torch.amp.GradScaler) -> None:
    """fit's update (model/train/runner.py), always taken here (a zero loss still back-propagates)."""
    optimizer.zero_grad(set_to_none=True)
    optimizer_step(optimizer, loss, scaler)


def pin(batch, device: torch.device):
    """A prepared batch (nested tuples of tensors) in pinned memory when the device is CUDA."""
    if device.type != "cuda":
        return batch
    if isinstance(batch, torch.Tensor):
        return batch.pin_memory()
    if isinstance(batch, tuple):
        return tuple(pin(t, device) for t in batch)
    return batch


def release(device: torch.device) -> None:
    """Return the memory of the networks just dropped, so that the next measurement's peak is its own."""
    if device.type == "cuda":
        torch.cuda.empty_cache()


def image_encoders(
    timer: Timer, cfg: RunConfig, dataset: PlaceDataset, images: ImageCache, eval_batch: int, precisions: list[str]
) -> dict[tuple[str, int], Result]:
    """(precision, batch) -> time per call of the eager image network in eval mode, decoded images from the CPU
    and the descriptors back to it (as evaluation runs it)."""
    device = timer.device
    torch.manual_seed(cfg.seed)
    net = build_image_network(cfg.image).to(device).eval()
    indices = np.arange(len(dataset))

    def encode(k: int, precision: str, batch: int) -> None:
        with torch.no_grad(), autocast(precision, device):
            net(images.batch(cycle(indices, batch, k)).to(device, non_blocking=True))[1].float().cpu()

    return {
        (precision, batch): timer.measure(f"image encoder {precision}, batch {batch}",
                                          lambda k, p=precision, b=batch: encode(k, p, b))
        for batch in (1, eval_batch) for precision in precisions
    }


def cloud_encoders(timer: Timer, cfg: RunConfig, dataset: PlaceDataset, eval_batch: int) -> dict[str, Result]:
    """Time per call of the eager cloud network (one scan; evaluation's batch) and of the exported TorchScript
    encoder (one scan), clouds read from disk and descriptors back on the CPU."""
    device = timer.device
    torch.manual_seed(cfg.seed)
    net = CloudNetwork(dataset.header.calibration, cfg.cloud).eval()
    indices = np.arange(len(dataset))
    results = {}
    scripted = None
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "cloud_encoder.pt"
        try:
            export_cloud_encoder(net, path)  # scripted on the CPU, as `vxp export` writes the artifact
            scripted = torch.jit.load(str(path), map_location=device).eval()
        except Exception as err:  # noqa: BLE001 - reported like a failed measurement
            traceback.print_exc()
            timer.failed = True
            results["script"] = Result(error=error_text(err))
    net.to(device)

    def eager(k: int, batch: int) -> None:
        with torch.no_grad():
            net([cloud_tensor(dataset, i).to(device, non_blocking=True) for i in cycle(indices, batch, k)]).cpu()

    def script(k: int) -> None:
        with torch.no_grad():
            scripted(cloud_tensor(dataset, cycle(indices, 1, k)[0]).to(device, non_blocking=True)).cpu()

    results["eager 1"] = timer.measure("cloud encoder eager, batch 1", lambda k: eager(k, 1))
    results["eager batch"] = timer.measure(f"cloud encoder eager, batch {eval_batch}", lambda k: eager(k, eval_batch))
    if scripted is not None:
        results["script"] = timer.measure("cloud encoder TorchScript, batch 1", script, SCRIPT_WARMUP * timer.warmup)
    return results


def scan_statistics(cfg: RunConfig, dataset: PlaceDataset, count: int = 8) -> tuple[float, float]:
    """Mean points and non-empty voxels per scan over `count` scans spread over the dataset."""
    voxelizer = CloudNetwork(dataset.header.calibration, cfg.cloud).voxelizer
    indices = evenly(len(dataset), count)
    clouds = [cloud_tensor(dataset, i)[:, :3] for i in indices]
    voxels = [int(voxelizer(cloud)[0].shape[0]) for cloud in clouds]
    return float(np.mean([len(c) for c in clouds])), float(np.mean(voxels))


def ms(result: Result, per: int = 1) -> str:
    if result.seconds is None:
        return "failed"
    value = 1000 * result.seconds / per
    return f"{value:.1f}" if value < 100 else f"{value:.0f}"


def rate(result: Result, per: int) -> str:
    if result.seconds is None:
        return "failed"
    value = per / result.seconds
    return f"{value:.2f}" if value < 10 else f"{value:.0f}"


def memory(result: Result) -> str:
    return "n/a" if result.peak_bytes is None else f"{result.peak_bytes / 2**20:.0f}"


def errors(results: list[Result]) -> list[str]:
    """A report's lines for the failed measurements, each a paragraph."""
    return [line for r in results if r.error is not None for line in (f"Failed: {r.error}", "")]


def device_line(device: torch.device) -> str:
    if device.type == "cuda":
        props = torch.cuda.get_device_properties(device)
        return (f"GPU {torch.cuda.get_device_name(device)} ({props.total_memory / 2**30:.0f} GiB, {device}), "
                f"CUDA {torch.version.cuda}; host: {machine()}")
    return f"CPU {machine()}"


def network_line(cfg: RunConfig) -> str:
    image, net = cfg.image, cfg.cloud.network
    if image.backbone == "vit":
        backbone = (f"ViT (patch {image.vit_patch_size}, dim {image.vit_embed_dim}, depth {image.vit_depth}, "
                    f"{image.vit_num_heads} heads)")
    else:
        backbone = f"MobileNetV2 (stride {image.mobilenet_stride})"
    return (f"image network {backbone} at {image.image_width} x {image.image_height}; cloud network VFE "
            f"{list(net.vfe_channels)}, encoders {list(net.encoder1)} / {list(net.encoder2)} / {list(net.encoder3)}, "
            f"{net.out_channels} output channels, voxels {list(cfg.cloud.voxel.voxel_size)} m (at most "
            f"{cfg.cloud.voxel.max_voxels})")


def paper_row(label: str, result: Result, paper_ms: float) -> list[str]:
    if result.seconds is None:
        return [label, "failed", f"{paper_ms:.0f}", "-"]
    return [label, ms(result), f"{paper_ms:.0f}", f"{1000 * result.seconds / paper_ms:.2f}x"]


def parity_row(stage: str, output: str, precision: str, result: Parity) -> list[str]:
    if result.error is not None or result.note is not None:
        text = "failed" if result.error is not None else "n/a"
        return [stage, precision, output, text, text, "-", "-"]
    scale = "-" if result.loss_scale is None else f"{result.loss_scale:.0f}"
    return [stage, precision, output, f"{result.relative_error:.2e}", f"{result.cosine:.6f}",
            f"{result.compared} of {result.parameters}", scale]


def run(args: argparse.Namespace) -> int:
    if not (args.data / HEADER_NAME).is_file():
        print(f"vxp bench gpu: error: {args.data} is not a place dataset (no {HEADER_NAME}); "
              "benchmarks/gpu.sh says how to generate one", file=sys.stderr)
        return 2
    if args.steps < 1 or args.warmup < 0:
        print("vxp bench gpu: error: --steps must be at least 1 and --warmup at least 0", file=sys.stderr)
        return 2
    device = resolve_device(args.device)
    cfg = new_run_config(args.data, "paper", args.overrides)
    dataset = read_dataset(args.data)
    paper_batches = Batches(cfg.train_image.batch.start, cfg.train_local.batch_size, EVAL_IMAGES, EVAL_CLOUDS)
    sizes = SMALL if args.small else paper_batches
    native_bf16 = bf16_supported(device)
    with_bf16 = args.bf16 == "on" or (args.bf16 == "auto" and native_bf16)
    with_fp16 = args.fp16 == "on" or (args.fp16 == "auto" and device.type == "cuda")
    encoder_precisions = ["fp32", "bf16"] if with_bf16 else ["fp32"]  # the encoders: fp32 and bf16 only
    precisions = encoder_precisions + (["fp16"] if with_fp16 else [])
    timer = Timer(device, args.warmup, args.steps, args.quiet)
    header = device_line(device)
    started = time.perf_counter()
    images = ImageCache(dataset, np.arange(len(dataset)), cfg.image.image_width, cfg.image.image_height, progress=False)
    points, voxels = scan_statistics(cfg, dataset)

    stages = {"1 image": image_stage_steps(timer, cfg, dataset, images, sizes.stage1, precisions)}
    release(device)  # each section's networks are gone when it returns
    stages["2 local"], stages["3 global"] = cloud_stage_steps(timer, cfg, dataset, images, sizes.stage23, precisions)
    release(device)
    image = image_encoders(timer, cfg, dataset, images, sizes.eval_images, encoder_precisions)
    release(device)
    cloud = cloud_encoders(timer, cfg, dataset, sizes.eval_clouds)
    total = time.perf_counter() - started

    spconv = "found (not imported, not timed)" if importlib.util.find_spec("spconv") is not None else "not installed"
    bf16_text = {True: "timed", False: "not timed"}[with_bf16]
    fp16_text = (f"{'on the GPU' if device.type == 'cuda' else 'emulated on a CPU'}, "
                 f"{'timed (training steps)' if with_fp16 else 'not timed'}")
    shrink = " **Shrunk (`--set` overrides, see Reproduce): not the paper's networks.**" if args.overrides else ""
    small = (f" **--small: {SMALL.stage1} images / {SMALL.stage23} scans per training step, evaluation batches "
             f"{SMALL.eval_images} / {SMALL.eval_clouds}: not the paper's batches.**" if args.small else "")
    reproduce = command(
        "vxp bench gpu", "--data", args.data, "--device", args.device, "--steps", args.steps, "--warmup", args.warmup,
        *(["--small"] if args.small else []), *(["--bf16", args.bf16] if args.bf16 != "auto" else []),
        *(["--fp16", args.fp16] if args.fp16 != "auto" else []),
        *(f"--set {shlex.quote(o)}" for o in args.overrides), "--out", args.out,
    )
    stage_rows, stage_results = [], []
    for stage, (timings, _) in stages.items():
        batch, unit = (sizes.stage1, "images") if stage == "1 image" else (sizes.stage23, "scans")
        for precision, t in timings.items():
            stage_rows.append([stage, precision, batch, ms(t.prepare), ms(t.step), f"{rate(t.step, batch)} {unit}",
                               memory(t.step)])
            stage_results += [t.step] + ([t.prepare] if precision == precisions[0] else [])
    outputs = {"1 image": "image descriptors", "2 local": "projected features", "3 global": "cloud descriptors"}
    parity_rows = [parity_row(stage, outputs[stage], precision, result)
                   for stage, (_, parities) in stages.items() for precision, result in parities.items()]
    parity_errors = [Result(error=r.error) for _, parities in stages.values() for r in parities.values()]
    parity_notes = sorted({r.note for _, parities in stages.values() for r in parities.values() if r.note})
    image_rows = [[precision, batch, ms(result), ms(result, batch), rate(result, batch), memory(result)]
                  for (precision, batch), result in image.items()]
    eval_image, eval_cloud = image[("fp32", sizes.eval_images)], cloud["eager batch"]
    paper_rows = [
        paper_row("image, eager fp32, 1 per call", image[("fp32", 1)], PAPER_MS["image"]),
        *([paper_row("image, eager bf16, 1 per call", image[("bf16", 1)], PAPER_MS["image"])] if with_bf16 else []),
        paper_row("scan, TorchScript fp32, 1 per call", cloud["script"], PAPER_MS["scan"]),
        paper_row("scan, eager fp32, 1 per call", cloud["eager 1"], PAPER_MS["scan"]),
    ]
    lines = [
        "# GPU check: paper-preset training steps and encoder speed",
        "",
        f"Machine: {header}.",
        "",
        (f"torch {torch.__version__} on `{device}`; float32 matmul precision {torch.get_float32_matmul_precision()}; "
         f"bf16 autocast: {'native' if native_bf16 else 'not native'} on this device, {bf16_text}; "
         f"fp16 autocast: {fp16_text}."),
        "",
        f"Networks: the paper preset (model/presets/paper.yaml), random weights: {network_line(cfg)}.{shrink}",
        "",
        f"Sparse convolutions: the torch backend (model/nets/sparse_conv.py); spconv: {spconv}.",
        "",
        (f"Data: `{command(args.data)}`, {len(dataset)} samples; {points:.0f} points and {voxels:.0f} voxels per scan"
         f" on average (8 scans).{small}"),
        "",
        (f"Each figure: the median of {args.steps} calls after {args.warmup} warm-up calls "
         f"({SCRIPT_WARMUP * args.warmup} for TorchScript, whose executor specialises over its first calls), "
         "synchronised before and after each; peak memory: torch.cuda.max_memory_allocated over the timed calls "
         f"(n/a on a CPU). All measurements took {total:.0f} s."),
        "",
        f"Reproduce: `{reproduce}`",
        "",
        "## Training steps",
        "",
        ("Each stage's two halves as it runs them (model/train/*_stage.py). Input: the pipeline's work for one batch "
         "on the CPU (augmentation, masks, cloud reads, voxelisation), done by DataLoader workers ahead of the step "
         "with `vxp train --workers N`, in line otherwise. Step: on a prepared batch (pinned on CUDA), the copies to "
         "the device, forward under autocast, loss, backward and Adam update (fp16's through fit's gradient scaler, "
         "torch.amp.GradScaler); stages 2 and 3 include the frozen image network's forward. Per second: samples "
         "through the step."),
        "",
        *table(["stage", "precision", "batch", "input (ms)", "step (ms)", "per second", "peak memory (MiB)"],
               stage_rows),
        "",
        *errors(stage_results),
        "## Precision parity",
        "",
        ("Each timed low precision against fp32, stage by stage, on one prepared batch with the same weights (the "
         "network's before that stage's timed steps: seeded random, stage 3's after stage 2's steps). The batch: the "
         f"first whose fp32 loss has a gradient, among the first {PARITY_BATCHES} or the timed ones (stage 1's "
         "triplet loss has none on a batch without a triplet). Compared: the stage's output (stage 1 the image "
         "network's descriptors, stage 2 the cloud network's projected features, stage 3 its descriptors) and each "
         "parameter's gradient of the "
         "stage's loss, the forward under autocast as in the step. Relative L2 error: ||low - fp32|| / ||fp32|| over "
         "the output. Lowest gradient cosine: the smallest over the parameters of the cosine between a parameter's "
         "two gradients, leaving out those without a gradient and those whose fp32 gradient's norm is under "
         f"{NEGLIGIBLE:g} of the largest one's (rounding noise about zero, such as the image head's bias, on which "
         "the translation-invariant triplet loss does not depend). These are vxp/bench/training.py's `parity`, which "
         "`vxp bench training` reports for bf16 on the CPU. fp16's gradients are those of the loss times a scale, "
         f"then divided by it, as torch.amp.GradScaler computes them: the scale starts at {LOSS_SCALE:.0f} "
         "(GradScaler's initial scale) and is halved while a gradient is not finite (its backoff); the last column "
         "gives the scale used."
         + ("" if parity_rows else " Only fp32 is timed here: nothing to compare.")),
        "",
        *([*table(["stage", "precision", "output", "output relative L2 error", "lowest gradient cosine",
                   "parameters compared", "loss scale"], parity_rows), ""] if parity_rows else []),
        *(line for note in parity_notes for line in (f"No figure: {note}.", "")),
        *errors(parity_errors),
        "## Eval encoders",
        "",
        ("Eager networks in eval mode, fp32, at evaluation's batch sizes (model/eval/evaluate.py), input from the CPU "
         "and descriptors back to it."),
        "",
        *table(["encoder", "batch", "per call (ms)", "descriptors per second", "peak memory (MiB)"],
               [[name, batch, ms(r), rate(r, batch), memory(r)]
                for name, batch, r in (("image", sizes.eval_images, eval_image),
                                       ("cloud", sizes.eval_clouds, eval_cloud))]),
        "",
        *errors([eval_image, eval_cloud]),
        "## TorchScript cloud encoder",
        "",
        ("The cloud encoder as `vxp export` writes it (export/artifacts.py `export_cloud_encoder`, scripted on the "
         "CPU), loaded onto the device; one scan per call (N x 4 points in, descriptor out), as the service calls it."),
        "",
        *table(["cloud encoder", "batch", "per call (ms)", "scans per second", "peak memory (MiB)"],
               [[name, 1, ms(cloud[key]), rate(cloud[key], 1), memory(cloud[key])]
                for name, key in (("TorchScript", "script"), ("eager", "eager 1"))]),
        "",
        *errors([cloud["script"], cloud["eager 1"]]),
        "## ViT-S/8 image encoder",
        "",
        "The eager image network in eval mode (autocast for bf16), one image per call and evaluation's batch.",
        "",
        *table(["precision", "batch", "per call (ms)", "per image (ms)", "images per second", "peak memory (MiB)"],
               image_rows),
        "",
        *errors(list(image.values())),
        "## Against the paper",
        "",
        (f"One sample per call here vs the paper's {PAPER_MS['image']:.0f} ms per image and {PAPER_MS['scan']:.0f} ms "
         "per scan (RTX 3080; another GPU, so a ratio, not a verdict)."),
        "",
        *table(["inference", "here (ms)", "paper (ms)", "here / paper"], paper_rows),
    ]
    write_report(args.out, lines)
    print(f"wrote {args.out}")
    return 1 if timer.failed else 0
