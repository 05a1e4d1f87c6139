"""`vxp export` tries faster image encoders (export/variants.py) and ships one only past the bar: the speed-up over
fp32 on this machine and the R@1 change on the run's dataset, both recorded in the manifest. The latencies are given
(tests/export/conftest.py), so each verdict is the one the figures call for on any machine."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import onnxruntime
import pytest

from export import cli, variants
from export.folder import export_run
from export.variants import (
    CANDIDATES,
    MAX_RECALL_CHANGE,
    MIN_SPEEDUP,
    RECALL_MODES,
    SAMPLES_PER_RUN,
    VariantCheck,
    median_latencies,
    variant_file,
    variants_entry,
)
from model.data.format import read_dataset
from model.data.loading import ImageCache
from model.errors import VxpError
from model.eval.artifacts import artifact_descriptors
from model.train.run_config import read_run_config
from service.encoders import Encoders
from tests.export.conftest import FP32_MS, latencies
from vxp.cli import main


def test_every_candidate_is_measured_and_judged_on_the_given_latencies(artifacts: Path) -> None:
    """The shared export: both candidates as fast as fp32 (1.00x), so both refused on speed, their files deleted."""
    manifest = json.loads((artifacts / "manifest.json").read_text())
    assert manifest["format"] == "vxp-artifacts/3"
    checks = manifest["variant_checks"]
    assert (checks["min_speedup"], checks["max_recall_change"]) == (MIN_SPEEDUP, MAX_RECALL_CHANGE)
    assert list(checks["candidates"]) == list(CANDIDATES) and checks["machine"] and checks["threads"] >= 1
    assert checks["samples_per_run"] == SAMPLES_PER_RUN and set(checks["queries"]) == set(RECALL_MODES)
    assert all(n > 0 for n in checks["queries"].values())
    assert manifest["image_encoder"]["variants"] == {}
    references = set()
    for name, figures in checks["candidates"].items():
        assert (figures["fp32_ms"], figures["ms"], figures["speedup"]) == (FP32_MS, FP32_MS, 1.0)
        assert set(figures["recall_at_1"]) == set(RECALL_MODES)
        references.add(tuple(f for f, _ in figures["recall_at_1"].values()))
        assert 0 < figures["min_cosine"] <= 1
        assert figures["shipped"] is False and figures["refused"].startswith("1.00x fp32 (< 1.3x)"), figures
        assert not (artifacts / variant_file(name)).exists()
    assert len(references) == 1  # every variant is compared with the same fp32 figures


def test_the_bar_ships_a_variant_at_the_bar_and_refuses_one_past_it_with_the_reason(tmp_path: Path) -> None:
    """variants_entry on given figures: at exactly MIN_SPEEDUP and MAX_RECALL_CHANGE shipped (file, sha256,
    figures), a hair slower or a hair further off refused with its reason recorded and its file deleted."""
    recall = {"2D-3D": (50.0, 50.5), "3D-2D": (40.0, 40.0), "2D-2D": (90.0, 89.5)}  # changes of 0.5 points
    off = {**recall, "3D-2D": (40.0, 40.75)}
    checks = [VariantCheck("at-bar", fp32_ms=1.3, ms=1.0, min_cosine=0.999, recall_at_1=recall),
              VariantCheck("slower", fp32_ms=1.29, ms=1.0, min_cosine=0.999, recall_at_1=recall),
              VariantCheck("further", fp32_ms=2.0, ms=1.0, min_cosine=0.999, recall_at_1=off)]
    for check in checks:
        (tmp_path / variant_file(check.name)).write_bytes(check.name.encode())
    shipped, bar = variants_entry(tmp_path, checks, {"2D-3D": 7}, MIN_SPEEDUP, MAX_RECALL_CHANGE, 2, 10)
    assert list(shipped) == ["at-bar"] and [p.name for p in tmp_path.iterdir()] == [variant_file("at-bar")]
    assert shipped["at-bar"] == {"file": variant_file("at-bar"), "sha256": hashlib.sha256(b"at-bar").hexdigest(),
                                 "speedup": 1.3, "ms": 1.0, "fp32_ms": 1.3, "min_cosine": 0.999,
                                 "recall_change": 0.5, "recall_at_1": {m: list(v) for m, v in recall.items()}}
    candidates = bar["candidates"]
    assert candidates["at-bar"]["shipped"] is True and "refused" not in candidates["at-bar"]
    assert candidates["slower"] == {**checks[1].entry(), "shipped": False, "refused": "1.29x fp32 (< 1.3x)"}
    assert candidates["further"] == {**checks[2].entry(), "shipped": False,
                                     "refused": "R@1 changes by 0.75 points (> 0.5)"}
    assert (bar["min_speedup"], bar["max_recall_change"], bar["threads"], bar["samples_per_run"]) == (1.3, 0.5, 2, 10)
    assert bar["queries"] == {"2D-3D": 7}


class Clocked:
    """An ONNX session stand-in whose every call moves a fake clock on by `seconds`."""

    def __init__(self, clock: list[float], seconds: float) -> None:
        self.clock, self.seconds, self.calls = clock, seconds, 0

    def run(self, outputs, feed) -> None:
        self.calls += 1
        self.clock[0] += self.seconds


def test_the_default_timer_times_each_session_in_turn(monkeypatch: pytest.MonkeyPatch) -> None:
    """median_latencies (what `vxp export` judges by): a warm-up, then `rounds` x `calls` timed calls of each session;
    on a fake clock its medians are exactly each session's time per call."""
    clock = [0.0]
    monkeypatch.setattr(variants.time, "perf_counter", lambda: clock[0])
    sessions = [Clocked(clock, 0.004), Clocked(clock, 0.001)]
    assert median_latencies(sessions, np.zeros((4, 4, 3), np.uint8), rounds=3, calls=2) == pytest.approx([4.0, 1.0])
    assert [s.calls for s in sessions] == [1 + 3 * 2] * 2


def test_a_variant_past_the_bar_is_shipped_and_the_service_loads_it(trained: Path, artifacts: Path,
                                                                     tmp_path: Path) -> None:
    out = tmp_path / "artifacts"
    manifest = export_run(trained, out, samples=4, progress=False, variants=("int8-dynamic",),
                          max_recall_change=100.0, threads=1, samples_per_run=10,
                          timer=latencies(FP32_MS, FP32_MS / 2))  # 2.00x fp32
    assert manifest["variant_checks"]["candidates"]["int8-dynamic"]["speedup"] == 2.0
    full = json.loads((artifacts / "manifest.json").read_text())["variant_checks"]["queries"]
    scored = manifest["variant_checks"]["queries"]  # 10 samples of each run, fewer queries among them
    assert manifest["variant_checks"]["samples_per_run"] == 10 and 0 < scored["2D-3D"] < full["2D-3D"]
    entry = manifest["image_encoder"]["variants"]["int8-dynamic"]
    path = out / "image_encoder.int8-dynamic.onnx"
    assert entry["file"] == path.name and entry["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
    assert list(manifest["variant_checks"]["candidates"]) == ["int8-dynamic"]
    # the model hash is the fp32 model's: maps filled before the switch stay valid
    both = (out / "image_encoder.onnx").read_bytes() + (out / "cloud_encoder.pt").read_bytes()
    assert manifest["model_hash"] == hashlib.sha256(both).hexdigest()
    dataset = read_dataset(read_run_config(trained).dataset)
    width, height = manifest["image_encoder"]["width"], manifest["image_encoder"]["height"]
    image = ImageCache(dataset, [2], width, height, progress=False).images[0]
    encoders = Encoders(out, threads=1)  # auto: the one shipped variant
    try:
        assert encoders.image_encoder == "int8-dynamic"
        descriptor, _ = encoders.encode_image(image)
    finally:
        encoders.close()
    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    np.testing.assert_allclose(descriptor, session.run(["descriptor"], {"image": image[None]})[0][0],
                               rtol=1e-5, atol=1e-6)
    # `vxp eval ARTIFACTS --image-encoder int8-dynamic` scores the variant (on any dataset)
    run = dataset.runs[0]
    images = ImageCache(dataset, dataset.run_indices(run), width, height, progress=False).images
    scored = artifact_descriptors(out, dataset, "image", progress=False, image_encoder="int8-dynamic")[run]
    np.testing.assert_allclose(scored, session.run(["descriptor"], {"image": images})[0], rtol=1e-4, atol=1e-5)
    with pytest.raises(VxpError, match="ships no image encoder 'int8-static'; it has fp32, int8-dynamic"):
        artifact_descriptors(out, dataset, "image", progress=False, image_encoder="int8-static")
    assert main(["eval", str(trained), "--image-encoder", "int8-dynamic"]) == 2  # a run has one image network


def test_refusal_names_each_failed_condition() -> None:
    recall = {"2D-3D": (50.0, 49.0), "3D-2D": (40.0, 40.2), "2D-2D": (90.0, 90.0)}
    fast = VariantCheck("int8-static", fp32_ms=3.0, ms=2.0, min_cosine=0.99, recall_at_1=recall)
    assert fast.speedup == 1.5 and fast.recall_change == pytest.approx(1.0)
    assert fast.refusal(1.3, 0.5) == "R@1 changes by 1.00 points (> 0.5)"
    assert fast.refusal(1.3, 1.0) is None
    slow = VariantCheck("int8-dynamic", fp32_ms=3.0, ms=3.1, min_cosine=0.99,
                        recall_at_1={"2D-3D": (50.0, float("nan"))})
    assert slow.refusal(1.3, 0.5) == "0.97x fp32 (< 1.3x); R@1 changes by nan points (> 0.5)"


def test_cli_variants_none_exports_fp32_alone(trained: Path, tmp_path: Path, capsys) -> None:
    import argparse

    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    out = tmp_path / "fp32"
    args = [str(trained), "--out", str(out), "--samples", "4", "--variants", "none", "--quiet"]
    assert cli.run(parser.parse_args(args)) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["image_encoder"]["variants"] == {} and "variant_checks" not in manifest
    assert "image encoder int8" not in capsys.readouterr().out
    with pytest.raises(VxpError, match="--variants none cannot be combined"):
        cli.run(parser.parse_args([str(trained), "--out", str(tmp_path / "x"), "--variants", "none", "int8-dynamic"]))
