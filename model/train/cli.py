"""`vxp train image|local|global|liploc|all --run RUN_DIR`: the training stages of a run's method on a place dataset
(VXP: image, local, global; Cattaneo et al.: image, global; LIP-Loc: liploc; model/train/run_config.py).

The first stage of a new run folder needs `--dataset` (and optionally `--preset`, `--set key=value`); the run's
resolved config.yaml then fixes every later stage, so it is written only once every input has checked (the
dataset read, the preset and overrides, the stage, --image-from, the device). A finished stage is skipped; an
interrupted one resumes from its last checkpoint; one training process holds a run folder at a time (`lock_run`).
`--image-from OTHER_RUN` reuses another run's trained image network (ablations train only the voxel branch
differently).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from model.config import preset_names
from model.data.format import PlaceDataset, read_dataset
from model.device import DEVICE_HELP, resolve_device
from model.errors import VxpError
from model.train.run_config import CONFIG_NAME, RunConfig, new_run_config, read_run_config, save_run_config
from model.train.runner import lock_run
from model.train.steps import image_source, reuse_image_network, train_stage

STAGES = ("image", "local", "global", "liploc")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("stage", choices=[*STAGES, "all"],
                        help="which stage to train ('all': every stage of the run's method, in order)")
    parser.add_argument("--run", required=True, type=Path, help="run folder (created on first use)")
    parser.add_argument("--dataset", type=Path, help="place-dataset folder (needed when the run folder is new)")
    parser.add_argument("--preset", default="cpu", help=f"config preset ({', '.join(preset_names())}: model/presets/)"
                        " or a YAML file; new runs only (default cpu)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config value, e.g. train_image.epochs=5 (new runs only; repeatable)")
    parser.add_argument("--image-from", type=Path, help="reuse the trained image network of another run folder")
    parser.add_argument("--device", default="auto", help=f"where to train: {DEVICE_HELP}; a run may resume on another")
    parser.add_argument("--workers", type=int, default=0, metavar="N",
                        help="input-pipeline processes preparing the batches ahead of each step (default 0: in the"
                             " training process; the batches are the same whatever N)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def prepare_run(
    run_dir: Path, dataset: Path | None, preset: str, overrides: list[str], stage: str = "all",
    image_from: Path | None = None,
) -> tuple[RunConfig, PlaceDataset, bool]:
    """The run's config, its dataset and whether the config is new: created from the preset for a new folder,
    read back (and never changed) otherwise. Writes nothing: every input is checked first (the dataset read and
    validated, the preset and overrides, the stage against the method, `image_from`), so a mistake leaves no
    config.yaml to fix the run to it; `run` saves a new config once all of them hold."""
    new = not (Path(run_dir) / CONFIG_NAME).is_file()
    if not new:
        cfg = read_run_config(run_dir)
        if overrides or (dataset is not None and Path(dataset).resolve() != Path(cfg.dataset)):
            raise VxpError(f"{run_dir}: this run's config is fixed by its {CONFIG_NAME};"
                           " use a new run folder to change it")
    elif dataset is None:
        raise VxpError(f"{run_dir}: new run folder: pass --dataset")
    else:
        cfg = new_run_config(dataset, preset, overrides)
    if stage != "all":
        cfg.check_stage(stage, run_dir)
    if image_from is not None:
        image_source(image_from, cfg)
    return cfg, read_dataset(cfg.dataset), new


def run(args: argparse.Namespace) -> int:
    if args.workers < 0:
        raise VxpError(f"--workers {args.workers}: must be 0 or more")
    device = resolve_device(args.device)
    inputs = (args.run, args.dataset, args.preset, args.overrides, args.stage, args.image_from)
    cfg, dataset, new = prepare_run(*inputs)
    with lock_run(args.run):
        if new and (args.run / CONFIG_NAME).is_file():  # another `vxp train` began the run meanwhile: its config holds
            cfg, dataset, new = prepare_run(*inputs)
        if new:
            save_run_config(args.run, cfg)
        if args.image_from is not None:
            reuse_image_network(args.run, args.image_from, cfg)
        for stage in cfg.stages if args.stage == "all" else (args.stage,):
            print(f"stage {stage}: {train_stage(args.run, dataset, cfg, stage, not args.quiet, device, args.workers)}")
    return 0
