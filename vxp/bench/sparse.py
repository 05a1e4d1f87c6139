"""`vxp bench sparse`: every sparse convolution of the voxel network, this project's layers (model/nets/sparse_conv.py)
against spconv's CPU build (model/nets/spconv_backend.py), forward and forward + backward, same weights and inputs.

The network runs once on a voxelised real KITTI scan (tests/data/kitti_object) to give each layer the input it has
in the network; then each layer is timed alone, the two backends alternating round by round, median of --repeats.
A stage's first submanifold layer builds the stage's pairs (ours: the Rulebook; spconv: its indice pairs) and the
later ones reuse them, as in the network, so the first row of a stage includes that cost. A regular (strided) layer
builds its own pairs every call on both. spconv's CPU kernels are only correct single-threaded, so both run at
--threads 1 (the default); the network's forward through all layers, VFE included, is the last row.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from common.report import command, table, write_report
from model.config import load_config
from model.errors import VxpError
from model.nets.sparse_conv import SparseTensor
from model.nets.spconv_backend import import_spconv
from model.nets.voxel_network import SubMStage, VoxelNetwork
from model.nets.voxelize import Voxelizer
from model.train import RunConfig
from vxp.bench import machine

KITTI_SCANS = Path(__file__).resolve().parents[2] / "tests" / "data" / "kitti_object" / "velodyne"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--presets", nargs="+", default=["cpu", "paper"], help="presets whose voxel network is timed")
    parser.add_argument("--scans", type=int, default=1, choices=[1, 2, 3],
                        help="KITTI scans voxelised into one batch (1: a query; more: a small training batch)")
    parser.add_argument("--repeats", type=int, default=10, help="timed rounds per layer and backend")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (spconv's CPU build needs 1)")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/sparse.md"), help="report")


@dataclass
class Row:
    name: str
    sites: str
    ours: tuple[float, float]  # forward, forward + backward (ms)
    spconv: tuple[float, float]


def median_ms(calls: dict[str, Callable[[], object]], repeats: int) -> dict[str, float]:
    """Median ms of each call, the calls alternating round by round after one warm-up each."""
    for call in calls.values():
        call()
    times: dict[str, list[float]] = {name: [] for name in calls}
    for _ in range(repeats):
        for name, call in calls.items():
            start = time.perf_counter()
            call()
            times[name].append(time.perf_counter() - start)
    return {name: 1e3 * float(np.median(t)) for name, t in times.items()}


def voxelised_batch(voxel_config, scans: int):
    clouds = [torch.from_numpy(np.fromfile(p, dtype="<f4").reshape(-1, 4).copy())
              for p in sorted(KITTI_SCANS.glob("*.bin"))[:scans]]
    return Voxelizer(voxel_config).batch(clouds)


def layer_cases(network, voxels, num_points, coords, batch_size: int):
    """(name, our layer, its input, stage rulebook builder or None, first of its stage) in network order."""
    cases = []
    with torch.no_grad():
        x = SparseTensor(network.vfe(voxels, num_points, coords), coords, network.input_shape, batch_size)
        for name in ("conv_input", "encoder1", "encoder2_down", "encoder2", "encoder3_down", "encoder3", "conv_out"):
            module = getattr(network, name)
            if isinstance(module, SubMStage):
                rulebook = module.rulebook(x)
                for i, block in enumerate(module.blocks):
                    cases.append((f"{name}.{i}", name, i, x))
                    x = block(x, rulebook)
            else:
                cases.append((name, name, None, x))
                x = module(x)
    return cases


def layer_of(network, stage: str, block: int | None):
    module = getattr(network, stage)
    return module.conv if block is None else module.blocks[block].conv


def timed_calls(network, stage: str, block: int | None, x):
    """(forward, forward + backward) calls of one layer on its network input, pairs built or reused as in the
    network."""
    layer = layer_of(network, stage, block)
    if block is None:
        def run(features):
            return layer(SparseTensor(features, x.indices, x.spatial_shape, x.batch_size))
    else:
        builder = getattr(network, stage).rulebook  # the backend's own: ours a Rulebook, spconv's an SpconvRulebook
        shared = builder(x)
        layer(x, shared)  # filled (spconv's pairs) by one call, as the stage's first layer fills it

        def run(features):
            rulebook = builder(x) if block == 0 else shared
            return layer(SparseTensor(features, x.indices, x.spatial_shape, x.batch_size), rulebook)

    with torch.no_grad():
        grad = torch.randn(run(x.features).features.shape, generator=torch.Generator().manual_seed(0))

    def forward():
        with torch.no_grad():
            return run(x.features)

    def backward():
        features = x.features.detach().requires_grad_(True)
        run(features).features.backward(grad)
        layer.weight.grad = None

    return forward, backward


def preset_rows(preset: str, scans: int, repeats: int) -> tuple[list[Row], str]:
    cloud = load_config(RunConfig, preset, {"dataset": "."}).cloud
    torch.manual_seed(0)
    ours = VoxelNetwork(cloud.voxel, cloud.network, "torch").eval()
    theirs = VoxelNetwork(cloud.voxel, cloud.network, "spconv").eval()
    theirs.load_state_dict(ours.state_dict())
    voxels, num_points, coords = voxelised_batch(cloud.voxel, scans)
    rows = []
    for name, stage, block, x in layer_cases(ours, voxels, num_points, coords, scans):
        ours_fwd, ours_bwd = timed_calls(ours, stage, block, x)
        spconv_fwd, spconv_bwd = timed_calls(theirs, stage, block, x)
        ms = median_ms({"of": ours_fwd, "sf": spconv_fwd, "ob": ours_bwd, "sb": spconv_bwd}, repeats)
        layer = layer_of(ours, stage, block)
        kind = "subm" if block is not None else f"conv s{layer.stride}"
        label = f"{name}: {kind} {layer.in_channels}->{layer.out_channels}"
        label += " (builds the pairs)" if block == 0 else ""
        rows.append(Row(label, str(len(x.indices)), (ms["of"], ms["ob"]), (ms["sf"], ms["sb"])))

    def whole(network):
        def call():
            with torch.no_grad():
                return network(voxels, num_points, coords, scans)
        return call

    ms = median_ms({"ours": whole(ours), "spconv": whole(theirs)}, repeats)
    rows.append(Row("network forward (VFE and every layer)", str(len(coords)), (ms["ours"], float("nan")),
                    (ms["spconv"], float("nan"))))
    grid = "x".join(str(s) for s in cloud.voxel.spatial_shape)
    return rows, f"voxels {'x'.join(f'{v:g}' for v in cloud.voxel.voxel_size)} m (grid {grid}), {len(coords)} voxels"


def _cell(value: float) -> str:
    return "-" if value != value else f"{value:.2f}"


def _ratio(ours: float, theirs: float) -> str:
    return "-" if ours != ours or theirs != theirs else f"{ours / theirs:.2f}x"


def report(tables: dict[str, tuple[list[Row], str]], args: argparse.Namespace, machine: str) -> str:
    line = command("vxp bench sparse --presets", *args.presets, "--scans", args.scans, "--repeats", args.repeats,
                   "--threads", args.threads)
    lines = ["# Sparse convolutions: this project's layers against spconv (CPU)", "",
             f"Command: `{line}`",
             f"Date: {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; machine: {machine}.",
             (f"Input: {args.scans} real KITTI scan(s) (tests/data/kitti_object) voxelised by the preset; each layer"
              " on the input it has in the network, the same weights on both backends; ms, median of the rounds;"
              " ratio = ours / spconv (below 1: ours faster). Sites: the layer's input sites."), ""]
    for preset, (rows, voxels) in tables.items():
        lines += [f"## Preset `{preset}` ({voxels})", "",
                  *table(["layer", "sites", "ours fwd", "spconv fwd", "ratio", "ours fwd+bwd", "spconv fwd+bwd",
                          "ratio"],
                         [[r.name, r.sites, _cell(r.ours[0]), _cell(r.spconv[0]), _ratio(r.ours[0], r.spconv[0]),
                           _cell(r.ours[1]), _cell(r.spconv[1]), _ratio(r.ours[1], r.spconv[1])] for r in rows],
                         align="lrrrrrrr"), ""]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    if args.repeats < 1 or args.threads < 1:
        raise VxpError("--repeats and --threads must be at least 1")
    import_spconv()  # a missing spconv is one line, before any work
    torch.set_num_threads(args.threads)
    tables = {preset: preset_rows(preset, args.scans, args.repeats) for preset in args.presets}
    print(write_report(args.out, report(tables, args, machine())))
    return 0
