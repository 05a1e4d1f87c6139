"""`vxp bench synthetic|training|encoders|service|faults|jpeg|georef|sensitivity|sparse|gpu`: the benchmarks, each
a script that writes a report under benchmarks/.

The drivers sit outside the runtime packages (they import whatever they measure); a driver's module is imported only
when it is chosen, so `vxp bench service` never loads the training code.
"""

from __future__ import annotations

import argparse
import importlib
import os

from common.host import cpu_model

BENCHMARKS: dict[str, tuple[str, str]] = {
    "synthetic": ("vxp.bench.synthetic", "train and evaluate VXP and its ablations on the small synthetic town"),
    "training": (
        "vxp.bench.training", "one stage-2/3 step of the cloud network: fp32 vs bf16 autocast, 1 vs 2 threads"
    ),
    "encoders": (
        "vxp.bench.encoders", "CPU speed of the exported encoders: eager vs ONNX Runtime / TorchScript, int8, threads"
    ),
    "service": ("vxp.bench.service", "FAISS search and HTTP query latency of the retrieval service"),
    "faults": (
        "vxp.bench.faults",
        (
            "what hostile and costly inputs cost the service: huge headers, lying LAS headers, slow and large"
            " decodes, a gzip bomb, integrity checks"
        ),
    ),
    "georef": ("vxp.bench.georef", "retrieval from a georeferenced LAZ map of a synthetic town vs per-scan maps"),
    "sensitivity": (
        "vxp.bench.sensitivity",
        "cross-modal recall of trained runs vs the query/database sampling interval and the camera-LiDAR offset",
    ),
    "jpeg": ("vxp.bench.jpeg", "retrieval through the service's JPEG draft decode against the whole decode"),
    "sparse": (
        "vxp.bench.sparse",
        (
            "every sparse convolution of the cpu and paper voxel networks, forward and backward,"
            " against spconv's CPU build"
        ),
    ),
    "gpu": (
        "vxp.bench.gpu", "GPU check: paper-preset training steps per stage, eval and TorchScript encoders, vs the paper"
    ),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    choices = "; ".join(f"{name}: {text}" for name, (_, text) in BENCHMARKS.items())
    parser.add_argument("benchmark", choices=list(BENCHMARKS), help=choices)
    parser.add_argument("options", nargs=argparse.REMAINDER, help="the benchmark's own options (see vxp bench NAME -h)")


def run(args: argparse.Namespace) -> int:
    module_name, help_text = BENCHMARKS[args.benchmark]
    module = importlib.import_module(module_name)
    parser = argparse.ArgumentParser(prog=f"vxp bench {args.benchmark}", description=help_text)
    module.add_arguments(parser)
    return module.run(parser.parse_args(args.options))


def machine() -> str:
    """The CPU, cores and torch threads, for a report's header."""
    import torch  # imported here: `vxp bench` itself loads no framework

    return (
        f"{cpu_model()}, {os.cpu_count()} cores visible, torch {torch.__version__}, {torch.get_num_threads()} threads"
    )
