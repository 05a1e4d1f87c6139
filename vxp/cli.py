"""The `vxp` command: one subcommand per job.

Each subcommand lives in its own module exposing `add_arguments(parser)` and `run(args)`. Modules are imported
only when their subcommand runs, so `vxp serve` never imports the training code and `vxp --help` is instant. On the
base install (`pip install vxp`, the service alone) the other commands say in one line how to add what they need.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from model.errors import VxpError

# name -> (module, one-line help, plain text: a % is a percent sign). The module is imported lazily.
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "synth": ("model.synth.cli", "generate a synthetic town place dataset (camera + LiDAR, several runs)"),
    "show": ("model.data.cli", "validate a place dataset and print its summary"),
    "split": (
        "model.data.validation",
        "write a validation dataset: the test places removed, validation regions in the training area",
    ),
    "merge": (
        "model.data.merge", "merge place datasets (towns, cities) into one for training, each kept apart in space"
    ),
    "train": ("model.train.cli", "train a run on a place dataset: one stage (image, local, global, liploc) or all"),
    "eval": ("model.eval.evaluate", "evaluate a trained run: 2D-3D, 3D-2D, 2D-2D, 3D-3D Recall@N and Recall@1%"),
    "serve": ("vxp.demo", "run the retrieval service over an artifact folder and a map store (--demo: a ready demo)"),
    "bench": (
        "vxp.bench",
        (
            "run a benchmark (synthetic, training, encoders, service, faults, jpeg, georef, sensitivity, sparse,"
            " gpu) and write its report under benchmarks/"
        ),
    ),
    "export": ("export.cli", "turn a trained run into the artifact folder the service loads, checking parity"),
    "convert": (
        "model.convert.cli",
        "convert a downloaded dataset (kitti, oxford, vivid, nuscenes, kitti360) into a place dataset",
    ),
    "georef": ("vxp.georef", "cut per-pose LiDAR scans out of georeferenced LAS/LAZ/PLY tiles into a bulk archive"),
    "store": ("vxp.store", "check a stopped service store: SQLite, schema, descriptor checksums, index files"),
}

# The import names of the `train` extra's distributions (pyproject.toml; tests/test_base_install.py keeps the two
# in step). A missing one of these is an installation without the extra, never a bug of the project.
TRAIN_IMPORTS = frozenset({"scipy", "yaml", "tqdm", "matplotlib", "open3d", "onnx", "rosbags", "httpx"})


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="vxp", description="VXP camera-LiDAR place recognition.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (_, help_text) in SUBCOMMANDS.items():
        # argparse %-formats an argument's help (not a description): a literal % is %% there
        sub.add_parser(name, help=help_text.replace("%", "%%"), description=help_text)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = build_parser()
    # Parse the command name first, then let the chosen module define its own arguments.
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in SUBCOMMANDS:
        parser.parse_args(argv)  # prints help or a usage error and exits
    name = argv[0]
    try:
        return _run(name, argv[1:])
    except ModuleNotFoundError as err:
        missing = (err.name or "").partition(".")[0]
        if missing not in TRAIN_IMPORTS:
            raise
        print(f"vxp {name}: error: this command needs the training dependencies (missing {missing}); "
              "install them with pip install 'vxp[train]'", file=sys.stderr)
        return 2


def _run(name: str, argv: list[str]) -> int:
    module = importlib.import_module(SUBCOMMANDS[name][0])
    sub_parser = argparse.ArgumentParser(prog=f"vxp {name}", description=SUBCOMMANDS[name][1])
    module.add_arguments(sub_parser)
    args = sub_parser.parse_args(argv)
    try:
        result = module.run(args)
        sys.stdout.flush()  # a closed pipe raises here, inside the handlers, not at exit
    except VxpError as err:
        print(f"vxp {name}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"vxp {name}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # the reader went away (`vxp eval RUN | head`): nothing left to say, as `cat` does
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # so the flush at exit does not fail again
        return 141
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
