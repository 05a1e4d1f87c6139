"""`vxp bench encoders` pieces on the tiny exported run: the variants it times agree with eager, and the report."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from export.artifacts import IMAGE_FILE, ImageEncoder
from model.data.format import read_dataset
from model.errors import VxpError
from model.nets.loaders import load_image_network
from model.train.run_config import read_run_config
from tests.paths import KITTI_OBJECT
from vxp.bench import encoders as bench


def test_latency_reports_median_and_p95(monkeypatch: pytest.MonkeyPatch) -> None:
    """On a fake clock: the warm-up calls are not timed; the timed calls took 5, 1, 4, 2 and 3 ms."""
    clock, durations = [0.0], iter([0.1, 0.1, 0.005, 0.001, 0.004, 0.002, 0.003])
    monkeypatch.setattr(bench.time, "perf_counter", lambda: clock[0])

    def call() -> None:
        clock[0] += next(durations)

    median, p95 = bench.latency(call, warmup=2, repeats=5)
    assert (median, p95) == pytest.approx((3.0, 4.8))
    assert next(durations, None) is None  # 2 + 5 calls


def test_every_image_variant_is_timed_and_the_fp32_ones_agree(artifacts: Path, trained: Path, tmp_path: Path) -> None:
    net, cfg = load_image_network(trained)
    images = bench.sample_images(read_dataset(read_run_config(trained).dataset), 3, cfg.image_width, cfg.image_height)
    variants = bench.image_variants(ImageEncoder(net).eval(), artifacts / IMAGE_FILE, tmp_path, threads=1,
                                    with_bf16=False, calibration=images)
    rows = bench.time_images(variants, images, warmup=1, repeats=2, progress=False)
    assert rows[0].name == "eager PyTorch fp32" and len(rows) == 7
    # int8, calibrated on these images
    assert rows[-1].name.startswith("ORT int8 static QDQ") and rows[-1].agreement > 0.8
    assert all(r.agreement >= 0.999 for r in rows if "fp32" in r.name)
    assert all(-1.0 <= r.agreement <= 1.0 + 1e-9 and 0 <= r.median_ms <= r.p95_ms for r in rows)
    out = tmp_path / "encoders.md"
    manifest = {"source": {"run": "tiny"}, "model_hash": "ab" * 32, "image_encoder": {"width": 64, "height": 48}}
    bench.write_report(out, {"image, CPU preset": rows}, {}, 40.0, 1.0, "vxp bench encoders X", manifest, 3.0, 0.5)
    text = out.read_text()
    assert "fp32: 40.0 GFLOP/s; bf16: 1.0 GFLOP/s" in text and "needs at least 1125 ms" in text
    assert text.count("| ORT ") == 6 and "Not measured in this run" in text


def test_verdict_compares_the_fastest_variant_with_the_targets() -> None:
    rows = [bench.Timing("eager PyTorch fp32", 300.0, 310.0, 1.0), bench.Timing("a", 150.0, 160.0, 0.9999),
            bench.Timing("b", 100.0, 120.0, 0.9995)]
    verdict = bench._verdict(rows, fp32=450.0)
    assert verdict.startswith("Fastest: b, p50 100 ms, 3.00x") and "not met" not in verdict and "take 100 ms" in verdict
    assert "not met" in bench._verdict(rows[:2], fp32=450.0)  # 150 ms > 120 ms


def test_the_real_kitti_scan_comes_from_the_kitti_option(tmp_path: Path) -> None:
    scan, camera = bench.kitti_scan_and_camera(KITTI_OBJECT)
    assert scan.shape[1] == 4 and len(scan) > 100_000 and (camera.image_width, camera.image_height) == (1242, 375)
    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    assert parser.parse_args(["A"]).kitti == Path("tests/data/kitti_object")
    with pytest.raises(VxpError, match="--kitti DIR"):
        bench.kitti_scan_and_camera(tmp_path)
