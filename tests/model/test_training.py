"""The three training stages and evaluation end to end on the tiny synthetic town, with resume and the CLI."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from model.data.format import read_dataset
from model.errors import VxpError
from model.eval.evaluate import evaluate_run
from model.nets.loaders import load_cloud_network
from model.train.image_stage import train_image
from model.train.run_config import new_run_config, read_run_config
from model.train.runner import lock_run
from tests.conftest import TINY
from vxp.cli import main


def test_each_stage_writes_weights_losses_and_a_curve(trained: Path) -> None:
    for stage in ("image", "local", "global"):
        folder = trained / stage
        assert (folder / "model.pt").is_file() and (folder / "loss_curve.png").stat().st_size > 0
        rows = (folder / "losses.csv").read_text().splitlines()
        assert rows[0].startswith("epoch,step,loss") and len(rows) > 1
        losses = [float(r.split(",")[2]) for r in rows[1:]]
        assert all(np.isfinite(losses))
        assert json.loads((folder / "summary.json").read_text())["wall_time_s"] >= 0
    cfg = read_run_config(trained)
    # derived from the cpu preset's MobileNet cut at stride 16: 96 channels, a 48 x 64 image -> a 3 x 4 map
    assert cfg.cloud.network.out_channels == 96 and cfg.cloud.feature_map == (3, 4)


def test_stage_three_starts_from_stage_two(trained: Path, town: Path, tmp_path: Path) -> None:
    local = load_cloud_network(trained / "local" / "model.pt").state_dict()
    final = load_cloud_network(trained / "global" / "model.pt").state_dict()
    # The voxel stack was fine-tuned from stage 2 (close, not equal); the head was trained.
    name = next(k for k in local if k.startswith("voxel_network") and k.endswith("weight"))
    assert not torch.equal(local[name], final[name])
    assert torch.allclose(local[name], final[name], atol=0.2)


def test_resume_repeats_an_uninterrupted_run(town: Path, tmp_path: Path) -> None:
    ds = read_dataset(town)
    cfg = new_run_config(town, "cpu", TINY)
    straight, resumed = tmp_path / "straight", tmp_path / "resumed"
    train_image(straight, ds, cfg.image, cfg.train_image, cfg.seed, progress=False)
    one_epoch = type(cfg.train_image)(**{**cfg.train_image.__dict__, "epochs": 1})
    train_image(resumed, ds, cfg.image, one_epoch, cfg.seed, progress=False)
    (resumed / "image" / "model.pt").unlink()  # as if it had stopped after epoch 1
    train_image(resumed, ds, cfg.image, cfg.train_image, cfg.seed, progress=False)
    a = torch.load(straight / "image" / "model.pt", weights_only=False)["state_dict"]
    b = torch.load(resumed / "image" / "model.pt", weights_only=False)["state_dict"]
    assert all(torch.allclose(a[k].float(), b[k].float(), atol=1e-5) for k in a)
    assert (straight / "image" / "losses.csv").read_text() == (resumed / "image" / "losses.csv").read_text()


def test_evaluation_writes_every_mode_and_caches_descriptors(trained: Path, town: Path) -> None:
    ds = read_dataset(town)
    results = evaluate_run(trained, ds, progress=False)
    assert set(results) == {"2D-3D", "3D-2D", "2D-2D", "3D-3D"}
    for evaluation in results.values():
        assert 0.0 <= evaluation.mean.recall_at_1_percent <= 100.0
        assert np.all(np.diff(evaluation.mean.recall_at) >= 0)  # Recall@N never falls as N grows
    report = json.loads((trained / "eval" / "results.json").read_text())
    assert "2D-3D" in json.dumps(report)
    assert (trained / "eval" / "recall_at_k.png").stat().st_size > 0
    cached = sorted(p.name for p in (trained / "eval" / "descriptors").rglob("*.npy"))
    assert len(cached) == 2 * len(ds.runs)  # one file per run and modality, reused on the next call
    before = {p: p.stat().st_mtime_ns for p in (trained / "eval" / "descriptors").rglob("*.npy")}
    evaluate_run(trained, ds, ["2D-3D"], progress=False)
    assert before == {p: p.stat().st_mtime_ns for p in (trained / "eval" / "descriptors").rglob("*.npy")}


def test_cli_refuses_to_change_a_fixed_run_and_needs_a_dataset(trained: Path, tmp_path: Path, capsys) -> None:
    assert main(["train", "image", "--run", str(trained), "--set", "train_image.epochs=9", "--quiet"]) == 2
    assert "fixed by its config.yaml" in capsys.readouterr().err
    assert main(["train", "image", "--run", str(tmp_path / "new"), "--quiet"]) == 2
    assert "pass --dataset" in capsys.readouterr().err
    assert main(["train", "image", "--run", str(tmp_path / "bad"), "--dataset", str(tmp_path), "--quiet"]) == 2
    assert "dataset.yaml: missing" in capsys.readouterr().err
    with pytest.raises(VxpError, match="unknown key"):
        new_run_config(tmp_path, "cpu", ["train_image.epoch=3"])


def test_a_second_training_process_on_a_run_folder_is_refused(trained: Path, capsys) -> None:
    before = (trained / "global" / "losses.csv").read_bytes()
    with lock_run(trained):  # as another `vxp train` on this run would hold it
        assert main(["train", "global", "--run", str(trained), "--quiet"]) == 2
        err = capsys.readouterr().err
        assert f"in use by another training process (pid {os.getpid()})" in err and err.count("\n") == 1
    assert (trained / "global" / "losses.csv").read_bytes() == before
    assert main(["train", "global", "--run", str(trained), "--quiet"]) == 0  # free again: the finished stage is skipped
    assert (trained / "global" / "losses.csv").read_bytes() == before


def _first_loss(stage_dir: Path) -> float:
    return float((stage_dir / "losses.csv").read_text().splitlines()[1].split(",")[2])


def _copy_stages(trained: Path, run: Path, stages: tuple[str, ...]) -> Path:
    """A new run folder holding the finished `stages` of the trained run (their weights and summaries)."""
    for stage in stages:
        (run / stage).mkdir(parents=True)
        for name in ("model.pt", "summary.json"):
            (run / stage / name).write_bytes((trained / stage / name).read_bytes())
    return run


def test_stages_two_and_three_train_in_bf16(trained: Path, town: Path, tmp_path: Path) -> None:
    """precision bf16: the encoder under autocast, everything saved in fp32, losses close to the fp32 run's."""
    from model.train.global_stage import train_global
    from model.train.local_stage import train_local

    ds = read_dataset(town)
    cfg = new_run_config(town, "cpu", [*TINY, "train_local.precision=bf16", "train_global.precision=bf16"])
    run = _copy_stages(trained, tmp_path / "bf16", ("image",))
    train_local(run, ds, cfg.cloud, cfg.train_local, cfg.seed, progress=False)
    train_global(run, ds, cfg.cloud, cfg.train_global, cfg.seed, progress=False)
    for stage in ("local", "global"):
        state = load_cloud_network(run / stage / "model.pt").state_dict()
        assert all(v.dtype in (torch.float32, torch.int64) for v in state.values())
        losses = [float(row.split(",")[2]) for row in (run / stage / "losses.csv").read_text().splitlines()[1:]]
        assert losses and all(np.isfinite(losses))
    # stage 2's first step has the fp32 run's weights and batch: the losses differ by bf16 rounding only
    first, first_fp32 = _first_loss(run / "local"), _first_loss(trained / "local")
    assert first != first_fp32 and abs(first - first_fp32) <= 0.05 * first_fp32


def test_stage_two_augments_scans_and_stage_three_adds_the_contrast_term(
    trained: Path, town: Path, tmp_path: Path
) -> None:
    from model.train.global_stage import train_global
    from model.train.local_stage import train_local

    ds = read_dataset(town)
    cfg = new_run_config(town, "cpu", [*TINY, "train_local.augment.point_dropout=0.5", "train_global.contrast=0.1"])
    augmented = _copy_stages(trained, tmp_path / "augmented", ("image",))
    train_local(augmented, ds, cfg.cloud, cfg.train_local, cfg.seed, progress=False)
    # the same weights and batch at the first step, fewer points: another loss
    first_augmented = _first_loss(augmented / "local")
    assert np.isfinite(first_augmented) and first_augmented != _first_loss(trained / "local")

    contrast = _copy_stages(trained, tmp_path / "contrast", ("image", "local"))
    train_global(contrast, ds, cfg.cloud, cfg.train_global, cfg.seed, progress=False)
    # the first step is the plain run's (same head, batch and augmentation) plus a positive InfoNCE term
    assert _first_loss(contrast / "global") > _first_loss(trained / "global")
    assert (contrast / "global" / "model.pt").is_file()


def test_least_squares_head_minimises_the_squared_error(trained: Path, town: Path) -> None:
    """The stage-3 head init: fitted to train-mode features (what the first steps see), with BatchNorm's running
    statistics left as they were; no small change of the fitted head lowers its squared error on the samples
    it was fitted to, and it beats predicting the teachers' mean."""
    from model.data.loading import ImageCache, cloud_tensor
    from model.nets.loaders import load_image_network
    from model.train.global_stage import least_squares_head

    ds = read_dataset(town)
    teacher, image_cfg = load_image_network(trained)
    indices = np.arange(0, len(ds), 3)
    batches = [indices[i : i + 8] for i in range(0, len(indices), 8)]
    images = ImageCache(ds, indices, image_cfg.image_width, image_cfg.image_height, progress=False)
    net = load_cloud_network(trained / "local" / "model.pt")
    buffers = {name: b.clone() for name, b in net.named_buffers()}
    least_squares_head(net, ds, teacher, images, batches, progress=False)
    assert not net.training
    assert all(torch.equal(b, buffers[name]) for name, b in net.named_buffers())
    net.train()
    with torch.no_grad():
        target = teacher(images.batch(indices))[1]
        pooled = []
        for batch in batches:
            projected = net.local_features([cloud_tensor(ds, i) for i in batch])
            pooled.append(net.gem.pool_segments(projected.features, projected.batch, len(batch)))
        pooled = torch.cat(pooled)

    def error(weight: torch.Tensor, bias: torch.Tensor) -> float:
        return float(((pooled @ weight.T + bias - target) ** 2).sum())

    weight, bias = net.head.weight.detach(), net.head.bias.detach()
    fitted = error(weight, bias)
    assert fitted < error(torch.zeros_like(weight), target.mean(0))
    generator = torch.Generator().manual_seed(0)
    for _ in range(5):
        dw = 1e-2 * torch.randn(weight.shape, generator=generator)
        db = 1e-2 * torch.randn(bias.shape, generator=generator)
        assert fitted <= error(weight + dw, bias + db) * (1 + 1e-4)


def test_stage_three_recalibrates_the_bias_to_zero_mean_residual(trained: Path, town: Path) -> None:
    """The CPU preset ends stage 3 with recalibrate_bias: over the training samples, the cloud descriptors as
    evaluation computes them have the teacher's mean; only the head's bias differs from the last epoch's
    weights, by the recorded shift."""
    from model.data.geometry import train_test_split
    from model.eval.evaluate import run_descriptors

    ds = read_dataset(town)
    assert read_run_config(trained).train_global.recalibrate_bias
    image = run_descriptors(trained, ds, "image", progress=False)
    cloud = run_descriptors(trained, ds, "cloud", progress=False)
    position = {int(i): (run, k) for run in ds.runs for k, i in enumerate(ds.run_indices(run))}
    rows = [position[int(i)] for i in train_test_split(ds)[0]]
    residual = np.stack([image[r][k] - cloud[r][k] for r, k in rows]).mean(0)
    assert np.abs(residual).max() < 1e-4

    last = torch.load(trained / "global" / "last.pt", weights_only=False)["model"]
    final = load_cloud_network(trained / "global" / "model.pt").state_dict()
    changed = [k for k in final if not torch.equal(final[k], last[k])]
    assert changed == ["head.bias"]
    shift = json.loads((trained / "global" / "summary.json").read_text())["bias_shift_norm"]
    assert shift > 0 and abs(float((final["head.bias"] - last["head.bias"]).norm()) - shift) < 1e-5


def test_bench_training_reports_both_stages(town: Path, tmp_path: Path) -> None:
    out = tmp_path / "training.md"
    args = ["bench", "training", "--data", str(town), "--batch", "2", "--image-batch", "4", "--rounds", "2",
            "--out", str(out)]
    assert main(args) == 0
    text = out.read_text()
    rows = [line for line in text.splitlines()
            if line.startswith(("| contiguous", "| channels_last", "| fp32", "| bf16"))]
    assert len(rows) == 8 and all(line.rstrip().endswith("x |") for line in rows)
    assert "| contiguous | 1 |" in text and "1.00x |" in text and "largest difference" in text
