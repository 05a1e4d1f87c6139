"""Device bugs caught without a GPU: every tensor the networks, losses and stage-3 fits create inside a forward
or backward must say which device it goes to (a tensor made without `device=` lands on the CPU while the
network runs on CUDA). The checks run on the CPU under a mode that refuses a factory call without `device=`;
plus `--device` itself, and the checkpoint's record of the device."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.overrides import TorchFunctionMode

from model.data.format import read_dataset
from model.data.loading import ImageCache, cloud_tensor
from model.device import resolve_device
from model.errors import VxpError
from model.nets.image_network import ImageNetworkConfig, build_image_network
from model.nets.loaders import LOCAL_STAGE, checkpoint_path, load_cloud_network, load_image_network
from model.train.global_stage import least_squares_head, recalibrate_bias
from model.train.losses import batch_hard_triplet_loss, global_loss, local_loss
from model.train.runner import OptimizerConfig, StageRun, adam_with_step_decay, autocast, fit
from model.train.sampler import batch_masks
from tests.model.test_cloud_network import cloud, small
from vxp.cli import main

FACTORIES = (torch.zeros, torch.ones, torch.empty, torch.full, torch.arange, torch.tensor, torch.as_tensor,
             torch.rand, torch.randn, torch.randint, torch.randperm, torch.eye, torch.linspace)


class ExplicitDevice(TorchFunctionMode):
    """Fails on any tensor factory called without `device=`."""

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func in FACTORIES and kwargs.get("device") is None:
            raise AssertionError(f"torch.{func.__name__} called without device=")
        return func(*args, **kwargs)


def test_the_mode_refuses_a_factory_without_a_device() -> None:
    with ExplicitDevice():
        torch.zeros(2, device="cpu")
        with pytest.raises(AssertionError, match=r"torch\.zeros called without device="):
            torch.zeros(2)


@pytest.mark.parametrize("backbone", ["vit", "mobilenet"])
def test_stage_1_forward_loss_and_backward_create_tensors_on_the_input_s_device(backbone: str) -> None:
    cfg = ImageNetworkConfig(backbone=backbone, image_height=32, image_width=48, vit_patch_size=8, vit_embed_dim=32,
                             vit_depth=2, vit_num_heads=2)
    net = build_image_network(cfg).train()
    x = torch.rand(4, 3, 32, 48)
    positive = torch.tensor([[0, 1, 0, 0], [1, 0, 0, 0], [0, 0, 0, 1], [0, 0, 1, 0]], dtype=torch.bool)
    with ExplicitDevice():
        _, descriptors = net(x)
        negative = ~positive & ~torch.eye(4, dtype=torch.bool, device="cpu")
        loss, _ = batch_hard_triplet_loss(descriptors, positive, negative, 0.3)
        loss.backward()
    assert all(p.grad is not None for p in net.head.parameters())


@pytest.mark.parametrize("precision", ["fp32", "bf16", "fp16"])
def test_stages_2_and_3_forward_loss_and_backward_create_tensors_on_the_input_s_device(precision: str) -> None:
    net = small().train()
    clouds = [cloud(600, 1), cloud(500, 2)]
    image_map, target = torch.rand(2, 6, 5, 7), torch.rand(2, 16)
    with ExplicitDevice():
        with autocast(precision, "cpu"):
            encoded = net.encode(clouds)
        projected = net.project(encoded)
        loss = local_loss(projected.features, image_map, projected.batch, projected.v, projected.u, projected.depth)
        loss = loss + global_loss(net.describe(projected, 2), target)
        loss.backward()
    assert all(p.grad is not None for p in net.parameters() if p.requires_grad)


def test_stage_3_fits_create_tensors_on_the_network_s_device_and_fit(trained: Path, town: Path) -> None:
    """Under the mode, the fits run; afterwards their results are checked against what each must give: the head
    solves the ridge normal equations on the train-mode features of its batches (its bias unpenalised), the
    recalibrated bias leaves a zero mean residual, the masks are the pairs' distances and headings."""
    dataset = read_dataset(town)
    teacher, image_cfg = load_image_network(trained)
    net = load_cloud_network(checkpoint_path(trained, LOCAL_STAGE))
    indices = np.array([0, 1, 2, 20, 21, 22])  # two stretches of the route: positives within, negatives across
    batches = [indices[:3], indices[3:]]
    images = ImageCache(dataset, indices, image_cfg.image_width, image_cfg.image_height, progress=False)
    before = net.head.weight.detach().clone()
    with ExplicitDevice():
        least_squares_head(net, dataset, teacher, images, batches, progress=False)
        weight, bias = net.head.weight.detach().double(), net.head.bias.detach().clone()
        shift = recalibrate_bias(net, dataset, teacher, images, indices, batch_size=3, progress=False)
        positive, negative = batch_masks(dataset, list(indices))  # made on the CPU by the sampler, moved by the stage
    assert not torch.equal(net.head.weight, before)

    buffers = {name: b.clone() for name, b in net.named_buffers()}
    net.train()
    with torch.no_grad():
        features = []
        for batch in batches:
            projected = net.local_features([cloud_tensor(dataset, i) for i in batch])
            features.append(net.gem.pool_segments(projected.features, projected.batch, len(batch)).double())
        x, y = torch.cat(features), teacher(images.batch(indices))[1].double()
    for name, b in net.named_buffers():
        b.copy_(buffers[name])
    xc, yc = x - x.mean(0), y - y.mean(0)
    gram = xc.T @ xc
    ridge = 1e-3 * float(gram.diagonal().mean())  # least_squares_head's ridge, relative to the features' energy
    normal = weight @ (gram + ridge * torch.eye(len(gram), dtype=gram.dtype)) - yc.T @ xc  # zero at the optimum
    assert float(normal.abs().max()) < 1e-4 * float((yc.T @ xc).abs().max())
    torch.testing.assert_close(bias.double(), y.mean(0) - weight @ x.mean(0), rtol=1e-4, atol=1e-5)

    net.eval()
    with torch.no_grad():
        predicted = net([cloud_tensor(dataset, i) for i in indices])
    torch.testing.assert_close(net.head.bias - bias, shift)
    assert float(shift.abs().max()) > 0 and float((y - predicted.double()).mean(0).abs().max()) < 1e-5

    xy, yaw, train = dataset.positions(indices), dataset.yaws(indices), dataset.header.train
    distance = np.linalg.norm(xy[:, None] - xy[None], axis=2)
    turn = np.abs((yaw[:, None] - yaw[None] + np.pi) % (2 * np.pi) - np.pi)
    others = ~np.eye(len(indices), dtype=bool)
    heading = turn < train.yaw_rad if train.yaw_rad is not None else True
    assert np.array_equal(positive.numpy(), (distance < train.positive_m) & heading & others)
    assert np.array_equal(negative.numpy(), (distance > train.negative_m) & others)
    assert positive.any() and negative.any()  # both kinds occur among these samples


def test_device_names_are_checked() -> None:
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto") == torch.device("cuda" if torch.cuda.is_available() else "cpu")
    with pytest.raises(VxpError, match="expected auto"):
        resolve_device("tpu")
    if not torch.cuda.is_available():
        with pytest.raises(VxpError, match="sees no CUDA device"):
            resolve_device("cuda:0")


def test_vxp_train_with_an_unavailable_device_is_a_one_line_error(tmp_path: Path, capsys) -> None:
    missing = "cuda:99" if torch.cuda.is_available() else "cuda"
    assert main(["train", "image", "--run", str(tmp_path / "r"), "--dataset", str(tmp_path), "--device", missing]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and ("sees no CUDA device" in err or "CUDA device(s) visible" in err)


def test_each_stage_records_its_device_and_a_run_resumes_wherever(trained: Path, tmp_path: Path) -> None:
    summary = json.loads((trained / "image" / "summary.json").read_text())
    assert summary["device"] == "cpu"
    weights = torch.load(trained / "global" / "model.pt", weights_only=False)
    assert all(t.device.type == "cpu" for t in weights["state_dict"].values())  # loads without a GPU
    # A checkpoint written on another device: its tensors load onto the model's device, the scaler state too.
    run = StageRun(tmp_path, "probe", ["lr"], "cpu")
    model = torch.nn.Linear(3, 1)
    optimizer, scheduler = adam_with_step_decay(model.parameters(), OptimizerConfig(epochs=2))
    data = [torch.rand(4, 3)]
    step = lambda batch: (model(batch).square().mean(), {"loss": 0.0})  # noqa: E731
    fit(run, model, optimizer, scheduler, 1, lambda epoch: data, step, "probe", progress=False)
    state = torch.load(run.last_path, weights_only=False)
    assert state["device"] == "cpu" and state["scaler"] == {}  # fp32: no gradient scaler
    state["device"] = "cuda:0"
    torch.save(state, run.last_path)
    resumed = StageRun(tmp_path, "probe", ["lr"], "cpu")
    assert fit(resumed, model, optimizer, scheduler, 2, lambda epoch: data, step, "probe", progress=False) == 2


def test_fp16_trains_with_a_gradient_scaler(tmp_path: Path) -> None:
    run = StageRun(tmp_path, "probe", ["lr"], "cpu")
    model = torch.nn.Linear(3, 1)
    optimizer, scheduler = adam_with_step_decay(model.parameters(), OptimizerConfig(epochs=1))
    before = model.weight.detach().clone()

    def step(batch):
        with autocast("fp16", "cpu"):
            out = model(batch)
        return out.float().square().mean(), {"loss": 0.0}

    fit(run, model, optimizer, scheduler, 1, lambda epoch: [torch.rand(4, 3)], step, "probe", progress=False,
        precision="fp16")
    assert torch.load(run.last_path, weights_only=False)["scaler"]["scale"] > 1
    assert not torch.equal(model.weight, before)
