"""`vxp bench training`: the cost of one training step, 1 vs 2 threads: stage 1's image network in the default
(NCHW) and channels-last memory formats, and stages 2/3's cloud network in fp32 and bf16 autocast.

An image step is stage 1's work for one batch at the preset's resolution: forward and backward of the image
network (the loss, a stand-in with the same backward, is the descriptors' mean square; augmentation and the
triplet mining, a small share of a step, are left out).

A step is what stages 2 and 3 spend on the cloud network for one batch of scans: voxelise, forward (VFE, sparse
convolutions, projection) and backward. The loss is the mean square of the projected features, a stand-in with
the same backward structure; the frozen image teacher is left out. The variants alternate round by round in one
process, so a noisy machine slows them alike; the report gives medians and ratios, and how far bf16's outputs and
gradients are from fp32's on the same batch.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from common.report import command, table, write_report
from model.data.format import HEADER_NAME, read_dataset
from model.data.loading import ImageCache, cloud_tensor
from model.data.subsample import evenly
from model.nets.cloud_network import CloudNetwork
from model.nets.image_network import ImageNetwork, build_image_network
from model.train import autocast, new_run_config
from vxp.bench import machine

VARIANTS = [("fp32", 1), ("bf16", 1), ("fp32", 2), ("bf16", 2)]
IMAGE_VARIANTS = [("contiguous", 1), ("channels_last", 1), ("contiguous", 2), ("channels_last", 2)]
MEMORY_FORMATS = {"contiguous": torch.contiguous_format, "channels_last": torch.channels_last}
NEGLIGIBLE = 1e-5  # parity: a parameter gradient this small against the largest one's norm is left out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", type=Path, default=Path("data/town-small"),
                        help="place dataset (e.g. the synthetic town)")
    parser.add_argument("--preset", default="cpu", help="preset whose cloud network is measured (default: cpu)")
    parser.add_argument("--batch", type=int, default=8, help="scans per step (the presets' stage-2/3 batch)")
    parser.add_argument("--image-batch", type=int, default=64,
                        help="images per stage-1 step (the cpu preset's largest batch)")
    parser.add_argument("--rounds", type=int, default=6, help="rounds of every variant (the first is warm-up)")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/training.md"), help="report to write")


def forward_backward(net: CloudNetwork, clouds: list[torch.Tensor], precision: str) -> torch.Tensor:
    """One step's cloud-network work, as stages 2 and 3 do it (the encoder under autocast, the projection after
    it); returns the projected features."""
    with autocast(precision):
        encoded = net.encode(clouds)
    projected = net.project(encoded)
    projected.features.square().mean().backward()
    return projected.features.detach()


def alternate(
    variants: list[tuple[str, int]], step: Callable[[str, Any], None], inputs: list[Any], rounds: int, desc: str
) -> dict[tuple[str, int], list[float]]:
    """Seconds of step(variant, input) for every (variant, threads) and input, the variants taking turns round by
    round so that a noisy machine slows them alike; the first round is warm-up and not kept."""
    times: dict[tuple[str, int], list[float]] = {variant: [] for variant in variants}
    for round_ in tqdm(range(rounds), desc=desc):
        for variant, threads in variants:
            torch.set_num_threads(threads)
            for x in inputs:
                start = time.perf_counter()
                step(variant, x)
                if round_:
                    times[(variant, threads)].append(time.perf_counter() - start)
    torch.set_num_threads(1)
    return times


def image_forward_backward(net: ImageNetwork, images: torch.Tensor, memory_format: str) -> torch.Tensor:
    """One stage-1 step's network work in the given memory format; returns the descriptors."""
    fmt = MEMORY_FORMATS[memory_format]
    net.to(memory_format=fmt)
    _, descriptors = net(images.contiguous(memory_format=fmt))
    descriptors.square().mean().backward()
    return descriptors.detach()


def image_steps(cfg, dataset, batch: int, rounds: int) -> tuple[dict[tuple[str, int], list[float]], float]:
    """Step times per image variant, alternating round by round, and the largest relative difference between
    the two formats' descriptors of one batch."""
    torch.manual_seed(0)
    net = build_image_network(cfg.image).train()
    indices = np.resize(evenly(len(dataset), batch), batch)  # a dataset smaller than the batch: its rows repeated
    images = ImageCache(dataset, indices, cfg.image.image_width, cfg.image.image_height, progress=False).batch(indices)

    def step(memory_format: str, x: torch.Tensor) -> None:
        image_forward_backward(net, x, memory_format)
        net.zero_grad(set_to_none=True)

    times = alternate(IMAGE_VARIANTS, step, [images], rounds, "image rounds")
    net.eval()  # no running-statistics update between the two formats' forwards
    with torch.no_grad():
        a, b = (net.to(memory_format=MEMORY_FORMATS[f])(images.contiguous(memory_format=MEMORY_FORMATS[f]))[1]
                for f in MEMORY_FORMATS)
    return times, float((a - b).abs().max() / a.abs().max())


def speed_table(label: str, variants: list[tuple[str, int]], times: dict[tuple[str, int], list[float]]) -> list[str]:
    """Markdown table: each (variant, threads)'s median step and its speed-up over the first variant's."""
    base = statistics.median(times[variants[0]])
    medians = [statistics.median(times[(variant, threads)]) for variant, threads in variants]
    return table([label, "threads", "step median (ms)", f"speed-up vs {variants[0][0]}, {variants[0][1]} thread"],
                 [[variant, threads, f"{1000 * median:.0f}", f"{base / median:.2f}x"]
                  for (variant, threads), median in zip(variants, medians)])


def output_and_gradients(
    net: torch.nn.Module, forward_backward: Callable[[str], torch.Tensor], precision: str
) -> tuple[torch.Tensor, list[torch.Tensor | None]]:
    """forward_backward(precision)'s output (float32) and the gradients it leaves in net's parameters, flattened
    (None for a parameter without one); the parameters' gradients are cleared before and after."""
    net.zero_grad(set_to_none=True)
    output = forward_backward(precision).detach().float()
    grads = [None if p.grad is None else p.grad.detach().flatten().float() for p in net.parameters()]
    net.zero_grad(set_to_none=True)
    return output, grads


def parity(
    reference: tuple[torch.Tensor, list[torch.Tensor | None]], other: tuple[torch.Tensor, list[torch.Tensor | None]]
) -> tuple[float, float, int]:
    """(relative L2 error of the output, lowest cosine between a parameter's two gradients, parameters compared),
    other vs reference, each from output_and_gradients on the same input and weights. A parameter without both
    gradients, or whose reference gradient is under NEGLIGIBLE of the largest one's norm (rounding noise about
    zero: a direction the loss does not depend on), is left out; the cosine is nan when none is left."""
    (full, full_grads), (low, low_grads) = reference, other
    norms = [0.0 if g is None else float(g.norm()) for g in full_grads]
    floor = NEGLIGIBLE * max(norms, default=0.0)
    cosines = [float(torch.nn.functional.cosine_similarity(a, b, dim=0))
               for a, b, norm in zip(full_grads, low_grads, norms) if a is not None and b is not None and norm > floor]
    return float((low - full).norm() / full.norm()), min(cosines, default=float("nan")), len(cosines)


def bf16_error(net: CloudNetwork, clouds: list[torch.Tensor]) -> tuple[float, float]:
    """(relative L2 error of the projected features, lowest cosine of a parameter gradient), bf16 vs fp32."""
    def forward(precision: str) -> torch.Tensor:
        return forward_backward(net, clouds, precision)

    error, cosine, _ = parity(output_and_gradients(net, forward, "fp32"), output_and_gradients(net, forward, "bf16"))
    return error, cosine


def run(args: argparse.Namespace) -> int:
    if not (args.data / HEADER_NAME).is_file():
        print(f"vxp bench training: error: {args.data} is not a place dataset (no {HEADER_NAME})", file=sys.stderr)
        return 2
    dataset = read_dataset(args.data)
    cfg = new_run_config(args.data, args.preset, [])
    torch.manual_seed(0)
    net = CloudNetwork(dataset.header.calibration, cfg.cloud).train()
    count = min(len(dataset), 4 * args.batch)
    batches = [[cloud_tensor(dataset, i)[:, :3] for i in range(first, count, 4)] for first in range(4)]
    header = machine()  # before the loops change the thread count
    image_times, format_difference = image_steps(cfg, dataset, args.image_batch, args.rounds)

    def step(precision: str, clouds: list[torch.Tensor]) -> None:
        forward_backward(net, clouds, precision)
        net.zero_grad(set_to_none=True)

    times = alternate(VARIANTS, step, batches, args.rounds, "cloud rounds")
    error, cosine = bf16_error(net, batches[0])
    sites = int(net.encode(batches[0]).features.shape[0])
    lines = [
        "# Training steps: the image network's memory format, the cloud network's precision",
        "",
        f"Machine: {header}; native bf16 (AVX512-BF16/AMX): {torch.cpu._is_avx512_bf16_supported()}.",
        "",
        f"Reproduce: `{command('vxp bench training --data', args.data, '--preset', args.preset, '--out', args.out)}`",
        "",
        "## Stage 1: image network, forward + backward",
        "",
        (
            f"Preset `{args.preset}` ({cfg.image.backbone}, {cfg.image.image_width} x {cfg.image.image_height}), "
            f"{args.image_batch} images per step; {args.rounds - 1} timed rounds per variant, alternating."
        ),
        "",
        *speed_table("memory format", IMAGE_VARIANTS, image_times),
        "",
        (
            f"Channels-last vs contiguous descriptors of one batch: largest difference {format_difference:.1e} of the"
            " largest value (the same arithmetic in another order)."
        ),
        "",
        "## Stages 2 and 3: cloud network, fp32 vs bf16 autocast",
        "",
        (
            f"Preset `{args.preset}`, {args.batch} scans per step from `{command(args.data)}` ({sites} output voxels"
            " in the first batch); "
            f"{args.rounds - 1} timed rounds x {len(batches)} batches per variant, alternating."
        ),
        "",
        *speed_table("precision", VARIANTS, times),
        "",
        (
            f"bf16 vs fp32 on one batch: projected features relative L2 error {error:.4f}; lowest cosine between a "
            f"parameter's bf16 and fp32 gradients {cosine:.4f}."
        ),
    ]
    write_report(args.out, lines)
    print(f"wrote {args.out}")
    return 0
