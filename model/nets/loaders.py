"""A trained run folder as the networks see it: where each stage's checkpoint lies, what a checkpoint holds, and
how each trained network is rebuilt from it. Training writes these files; evaluation, export and the benchmarks
read them through this module only.

    RUN/config.yaml          the run's resolved config (its `dataset:` names the place dataset)
    RUN/image/model.pt       stage 1: {"state_dict", "config": ImageNetworkConfig as a dict}
    RUN/local/model.pt       stage 2: a cloud checkpoint (`cloud_checkpoint`)
    RUN/global/model.pt      stage 3: a cloud checkpoint, the cloud encoder of the trained model
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import torch
import yaml

from model.config import from_dict, to_dict
from model.data.format import Calibration
from model.errors import VxpError
from model.nets.cloud_network import CloudNetwork, CloudNetworkConfig
from model.nets.image_network import ImageNetwork, ImageNetworkConfig, build_image_network

CONFIG_NAME = "config.yaml"
CHECKPOINT_NAME = "model.pt"
IMAGE_STAGE, LOCAL_STAGE, GLOBAL_STAGE = "image", "local", "global"


def checkpoint_path(run_dir: Path, stage: str) -> Path:
    return Path(run_dir) / stage / CHECKPOINT_NAME


def run_config_path(run_dir: Path) -> Path:
    """RUN/config.yaml, which must exist: it is what makes a folder a run."""
    path = Path(run_dir) / CONFIG_NAME
    if not path.is_file():
        raise VxpError(f"{path}: not a VXP run folder (no {CONFIG_NAME}); start one with `vxp train image`")
    return path


def run_dataset(run_dir: Path) -> Path:
    """The place dataset a run was trained on, as its config.yaml records it."""
    path = run_config_path(run_dir)
    try:
        dataset = (yaml.safe_load(path.read_text(encoding="utf-8")) or {}).get("dataset")
    except (OSError, yaml.YAMLError, AttributeError) as err:
        raise VxpError(f"{path}: cannot read the run's config: {err}") from None
    if not isinstance(dataset, str):
        raise VxpError(f"{path}: no `dataset:` path in the run's config")
    return Path(dataset)


def load_weights(path: Path) -> dict[str, Any]:
    if not Path(path).is_file():
        raise VxpError(f"{path}: no trained weights here (did the previous stage finish?)")
    return torch.load(path, map_location="cpu", weights_only=False)


def load_image_network(run_dir: Path) -> tuple[ImageNetwork, ImageNetworkConfig]:
    """The trained stage-1 network of a run folder, frozen (eval mode, no gradients), and its config."""
    saved = load_weights(checkpoint_path(run_dir, IMAGE_STAGE))
    cfg = ImageNetworkConfig(**{**saved["config"], "pretrained": None})  # the weights come from the checkpoint
    net = build_image_network(cfg)
    net.load_state_dict(saved["state_dict"])
    net.requires_grad_(False)
    return net.eval(), cfg


def cloud_checkpoint(net: CloudNetwork, cfg: CloudNetworkConfig, calibration: Calibration) -> dict:
    """What a trained cloud network is saved as: weights plus what rebuilds it (config and camera)."""
    return {"state_dict": net.state_dict(), "config": to_dict(cfg), "calibration": dataclasses.asdict(calibration)}


def load_cloud_checkpoint(
    path: Path, sparse_backend: str = "torch"
) -> tuple[CloudNetwork, CloudNetworkConfig, Calibration]:
    """A cloud network saved by stage 2 or 3 (`cloud_checkpoint`), in eval mode, with its config and camera. The
    weights are the same whichever sparse backend trained them, so any backend loads them."""
    saved = load_weights(path)
    cfg, calibration = from_dict(CloudNetworkConfig, saved["config"]), from_dict(Calibration, saved["calibration"])
    net = CloudNetwork(calibration, cfg, sparse_backend)
    net.load_state_dict(saved["state_dict"])
    return net.eval(), cfg, calibration


def load_cloud_network(path: Path, sparse_backend: str = "torch") -> CloudNetwork:
    return load_cloud_checkpoint(path, sparse_backend)[0]
