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
from torch import nn

from model.config import from_dict, to_dict
from model.data.format import Calibration
from model.errors import VxpError
from model.nets.cattaneo_network import CattaneoNetwork, CattaneoNetworkConfig
from model.nets.cloud_network import CloudNetwork, CloudNetworkConfig
from model.nets.image_network import ImageNetwork, ImageNetworkConfig, build_image_network
from model.nets.liploc_network import RangeImageNetworkConfig, build_range_image_network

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


def image_checkpoint(net: ImageNetwork, cfg: ImageNetworkConfig) -> dict:
    """What a trained image network is saved as: weights and the config that rebuilds it."""
    return {"state_dict": net.state_dict(), "config": cfg.to_dict()}


def load_image_network(run_dir: Path) -> tuple[ImageNetwork, ImageNetworkConfig]:
    """The trained stage-1 network of a run folder, frozen (eval mode, no gradients), and its config."""
    saved = load_weights(checkpoint_path(run_dir, IMAGE_STAGE))
    cfg = ImageNetworkConfig(**{**saved["config"], "pretrained": None})  # the weights come from the checkpoint
    net = build_image_network(cfg)
    net.load_state_dict(saved["state_dict"])
    net.requires_grad_(False)
    return net.eval(), cfg


# The cloud networks a run can train, by the name its checkpoints record: VXP's, and the baselines' (issue 22)
CloudNetworkConfigs = CloudNetworkConfig | CattaneoNetworkConfig | RangeImageNetworkConfig
CLOUD_NETWORKS: dict[str, type] = {"vxp": CloudNetworkConfig, "cattaneo": CattaneoNetworkConfig,
                                   "liploc": RangeImageNetworkConfig}


def cloud_network_name(cfg: CloudNetworkConfigs) -> str:
    return next(name for name, kind in CLOUD_NETWORKS.items() if isinstance(cfg, kind))


def build_cloud_network(cfg: CloudNetworkConfigs, calibration: Calibration, sparse_backend: str = "torch") -> nn.Module:
    """A new cloud network of the config's kind (VXP's needs the camera; the sparse backend is the voxel networks')."""
    if isinstance(cfg, CattaneoNetworkConfig):
        return CattaneoNetwork(cfg, sparse_backend)
    if isinstance(cfg, RangeImageNetworkConfig):
        return build_range_image_network(cfg)
    return CloudNetwork(calibration, cfg, sparse_backend)


def cloud_checkpoint(net: nn.Module, cfg: CloudNetworkConfigs, calibration: Calibration) -> dict:
    """What a trained cloud network is saved as: weights plus what rebuilds it (its kind, config and camera)."""
    return {"state_dict": net.state_dict(), "network": cloud_network_name(cfg), "config": to_dict(cfg),
            "calibration": dataclasses.asdict(calibration)}


def load_cloud_checkpoint(
    path: Path, sparse_backend: str = "torch"
) -> tuple[nn.Module, CloudNetworkConfigs, Calibration]:
    """A cloud network saved by a training stage (`cloud_checkpoint`), in eval mode, with its config and camera. The
    weights are the same whichever sparse backend trained them, so any backend loads them. Checkpoints written
    before the baselines existed name no network: they are VXP's."""
    saved = load_weights(path)
    name = saved.get("network", "vxp")
    if name not in CLOUD_NETWORKS:
        raise VxpError(f"{path}: unknown cloud network {name!r} (known: {', '.join(CLOUD_NETWORKS)})")
    cfg, calibration = from_dict(CLOUD_NETWORKS[name], saved["config"]), from_dict(Calibration, saved["calibration"])
    if isinstance(cfg, RangeImageNetworkConfig):  # its weights come from the checkpoint, not the backbone's file
        cfg = dataclasses.replace(cfg, encoder=dataclasses.replace(cfg.encoder, pretrained=None))
    net = build_cloud_network(cfg, calibration, sparse_backend)
    net.load_state_dict(saved["state_dict"])
    return net.eval(), cfg, calibration


def load_cloud_network(path: Path, sparse_backend: str = "torch") -> nn.Module:
    return load_cloud_checkpoint(path, sparse_backend)[0]
