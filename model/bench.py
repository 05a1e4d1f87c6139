"""`vxp bench synthetic|encoders|service`: the benchmarks, each a script that writes a report under benchmarks/.

Each benchmark lives with the package it measures; its module is imported only when chosen, so
`vxp bench service` never loads the training code.
"""

from __future__ import annotations

import argparse
import importlib

BENCHMARKS: dict[str, tuple[str, str]] = {
    "synthetic": ("model.bench_synthetic", "train and evaluate VXP and its ablations on the small synthetic town"),
    "encoders": ("export.bench", "CPU speed of the exported encoders: eager vs ONNX Runtime / TorchScript, int8, threads"),
    "service": ("service.bench", "FAISS search and HTTP query latency of the retrieval service"),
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
