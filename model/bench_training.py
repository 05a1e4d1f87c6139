"""`vxp bench training`: the cost of one stage-2/3 step of the cloud network, fp32 vs bf16 autocast, 1 vs 2 threads.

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
from pathlib import Path

import torch
from tqdm import tqdm

from model.bench import machine
from model.cloud_network import CloudNetwork
from model.data.format import HEADER_NAME, read_dataset
from model.place_data import cloud_tensor
from model.run_config import new_run_config
from model.training import autocast

VARIANTS = [("fp32", 1), ("bf16", 1), ("fp32", 2), ("bf16", 2)]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", type=Path, default=Path("data/town-small"), help="place dataset (e.g. the synthetic town)")
    parser.add_argument("--preset", default="cpu", help="preset whose cloud network is measured (default: cpu)")
    parser.add_argument("--batch", type=int, default=8, help="scans per step (the presets' stage-2/3 batch)")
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


def bf16_error(net: CloudNetwork, clouds: list[torch.Tensor]) -> tuple[float, float]:
    """(relative L2 error of the projected features, lowest cosine of a parameter gradient), bf16 vs fp32."""
    results = []
    for precision in ("fp32", "bf16"):
        net.zero_grad(set_to_none=True)
        features = forward_backward(net, clouds, precision)
        results.append((features, [p.grad.flatten() for p in net.parameters() if p.grad is not None]))
    (full, full_grads), (mixed, mixed_grads) = results
    cosine = min(float(torch.nn.functional.cosine_similarity(a, b, dim=0)) for a, b in zip(full_grads, mixed_grads))
    return float((mixed - full).norm() / full.norm()), cosine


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
    header = machine()  # before the loop changes the thread count
    times: dict[tuple[str, int], list[float]] = {variant: [] for variant in VARIANTS}
    for round_ in tqdm(range(args.rounds), desc="rounds"):
        for precision, threads in VARIANTS:
            torch.set_num_threads(threads)
            for clouds in batches:
                start = time.perf_counter()
                forward_backward(net, clouds, precision)
                if round_:
                    times[(precision, threads)].append(time.perf_counter() - start)
            net.zero_grad(set_to_none=True)
    torch.set_num_threads(1)
    error, cosine = bf16_error(net, batches[0])
    base = statistics.median(times[VARIANTS[0]])
    sites = int(net.encode(batches[0]).features.shape[0])
    lines = [
        "# Training step of the cloud network: fp32 vs bf16 autocast",
        "",
        f"Machine: {header}; native bf16 (AVX512-BF16/AMX): {torch.cpu._is_avx512_bf16_supported()}.",
        f"Preset `{args.preset}`, {args.batch} scans per step from `{args.data}` ({sites} output voxels in the first batch); "
        f"{args.rounds - 1} timed rounds x {len(batches)} batches per variant, alternating.",
        "",
        f"Reproduce: `vxp bench training --data {args.data} --preset {args.preset} --out {args.out}`",
        "",
        "| precision | threads | step median (ms) | speed-up vs fp32, 1 thread |",
        "|---|---|---|---|",
    ]
    for precision, threads in VARIANTS:
        median = statistics.median(times[(precision, threads)])
        lines.append(f"| {precision} | {threads} | {1000 * median:.0f} | {base / median:.2f}x |")
    lines += [
        "",
        f"bf16 vs fp32 on one batch: projected features relative L2 error {error:.4f}; lowest cosine between a "
        f"parameter's bf16 and fp32 gradients {cosine:.4f}.",
        "",
    ]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines))
    print(f"wrote {args.out}")
    return 0
