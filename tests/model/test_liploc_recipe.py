"""LIP-Loc's training recipe from the authors' public code (issue 35): random rectangular cut-outs of both inputs,
AdamW with a learning rate per module, and a plateau schedule; the `liploc` preset turns it on."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from torch import nn

from model.train.augment import CutoutConfig, random_cutout
from model.train.liploc_stage import liploc_optimizer, liploc_parameter_groups
from model.train.run_config import LipLocTrainConfig, new_run_config
from tests.model.test_baselines import TINY_LIPLOC, _train

RECIPE = ["train_liploc.optimizer=adamw", "train_liploc.schedule=plateau", "train_liploc.plateau_patience=0",
          "train_liploc.cutout={p: 0.9}"]


def test_cutout_erases_one_rectangle_within_the_scale_bounds_with_its_probability() -> None:
    images = torch.rand(200, 3, 32, 48) + 0.5  # no pixel is zero before the cut-out
    g = torch.Generator().manual_seed(0)
    assert torch.equal(random_cutout(images, CutoutConfig(p=0.0), g), images)
    cfg = CutoutConfig(p=1.0, scale=(0.05, 0.2))
    before = images.clone()
    out = random_cutout(images, cfg, g)
    assert torch.equal(images, before)  # the input is left as it was
    erased = out == 0
    assert erased.any(dim=(1, 2, 3)).all()  # every sample changed
    for mask in erased:
        assert torch.equal(mask[0], mask[1]) and torch.equal(mask[0], mask[2])  # all channels alike
        rows, cols = mask[0].any(dim=1).nonzero(), mask[0].any(dim=0).nonzero()
        height, width = int(rows.max() - rows.min() + 1), int(cols.max() - cols.min() + 1)
        assert int(mask[0].sum()) == height * width  # one rectangle
        share = height * width / (32 * 48)
        assert 0.05 * 0.8 <= share <= 0.2 * 1.2  # the draw's area, up to rounding of its sides
    # p = 0.9: about nine samples in ten get one, seeded
    changed = (random_cutout(images, CutoutConfig(p=0.9), torch.Generator().manual_seed(1)) == 0).any(dim=(1, 2, 3))
    assert 0.8 <= float(changed.float().mean()) <= 0.97
    again = random_cutout(images, CutoutConfig(p=0.9), torch.Generator().manual_seed(1))
    assert torch.equal((again == 0).any(dim=(1, 2, 3)), changed)


def test_cutout_config_is_checked() -> None:
    for bad in ({"p": 1.5}, {"scale": (0.5, 0.1)}, {"ratio": (0.0, 1.0)}):
        with pytest.raises(ValueError, match="cutout"):
            CutoutConfig(**bad)


def _encoders(tmp_path: Path) -> tuple[nn.ModuleDict, LipLocTrainConfig]:
    from model.nets.image_network import build_image_network
    from model.nets.liploc_network import build_range_image_network

    cfg = new_run_config(tmp_path, "liploc-cpu", [*TINY_LIPLOC, "image.pretrained=null",
                                                  "liploc.encoder.pretrained=null", *RECIPE])
    encoders = nn.ModuleDict({"image": build_image_network(cfg.image), "lidar": build_range_image_network(cfg.liploc)})
    return encoders, cfg.train_liploc


def test_adamw_groups_have_their_learning_rates_and_cover_every_trainable_parameter_once(tmp_path: Path) -> None:
    encoders, cfg = _encoders(tmp_path)
    cfg = LipLocTrainConfig(optimizer="adamw", lr_image_encoder=1e-5, lr_cloud_encoder=1e-4, lr_heads=1e-3,
                            weight_decay=1e-3)
    groups = liploc_parameter_groups(encoders, cfg)
    assert [g["lr"] for g in groups] == [1e-5, 1e-4, 1e-3] and {g["weight_decay"] for g in groups} == {1e-3}
    ids = [id(p) for g in groups for p in g["params"]]
    assert len(ids) == len(set(ids)) and set(ids) == {id(p) for p in encoders.parameters() if p.requires_grad}
    assert {id(p) for p in groups[0]["params"]} == {id(p) for p in encoders["image"].backbone.parameters()}
    assert {id(p) for p in groups[1]["params"]} == {id(p) for p in encoders["lidar"].encoder.backbone.parameters()}
    heads = {id(p) for net in (encoders["image"].head, encoders["lidar"].encoder.head) for p in net.parameters()}
    assert heads <= {id(p) for p in groups[2]["params"]}
    optimizer, _ = liploc_optimizer(encoders, cfg)
    assert isinstance(optimizer, torch.optim.AdamW) and [g["lr"] for g in optimizer.param_groups] == [1e-5, 1e-4, 1e-3]
    # the other choice stays Adam with one learning rate and the step decay
    optimizer, scheduler = liploc_optimizer(encoders, LipLocTrainConfig(lr=2e-4, lr_decay=0.5, lr_decay_every=1))
    assert isinstance(optimizer, torch.optim.Adam) and len(optimizer.param_groups) == 1
    optimizer.step()
    scheduler.step()
    assert optimizer.param_groups[0]["lr"] == pytest.approx(1e-4)


def test_the_plateau_schedule_lowers_the_rate_after_patience_epochs_without_improvement() -> None:
    net = nn.Linear(2, 2)
    cfg = LipLocTrainConfig(optimizer="adam", lr=1e-3, schedule="plateau", plateau_factor=0.5, plateau_patience=2)
    optimizer, scheduler = liploc_optimizer(nn.ModuleDict({"x": net}), cfg)
    rates = []
    for loss in (1.0, 0.9, 0.95, 0.95, 0.97, 0.8):  # best 0.9 at epoch 2, then three epochs without improvement
        scheduler.step(loss)
        rates.append(optimizer.param_groups[0]["lr"])
    assert rates == pytest.approx([1e-3, 1e-3, 1e-3, 1e-3, 5e-4, 5e-4])


def test_the_paper_preset_turns_the_recipe_on(tmp_path: Path) -> None:
    cfg = new_run_config(tmp_path, "liploc").train_liploc
    assert (cfg.optimizer, cfg.schedule, cfg.cutout.p) == ("adamw", "plateau", 0.9)
    assert (cfg.lr_image_encoder, cfg.lr_cloud_encoder, cfg.lr_heads, cfg.weight_decay) == (1e-5, 1e-4, 1e-3, 1e-3)
    cpu = new_run_config(tmp_path, "liploc-cpu").train_liploc  # the CPU presets are not screened with it yet
    assert (cpu.optimizer, cpu.schedule, cpu.cutout.p) == ("adam", "step", 0.0)


def test_a_tiny_liploc_training_runs_with_the_recipe(town: Path, tmp_path: Path) -> None:
    run = tmp_path / "liploc"
    _train(run, town, "liploc-cpu", [*TINY_LIPLOC, *RECIPE, "train_liploc.epochs=2"])
    assert json.loads((run / "liploc" / "summary.json").read_text())["epochs"] == 2
    assert (run / "global" / "model.pt").is_file() and (run / "image" / "model.pt").is_file()
