"""The synthetic study: its descriptor-fit diagnostic on descriptors whose fit is known, the report of several
cloud-stage seeds, and --report-only."""

from __future__ import annotations

import numpy as np
import pytest

from vxp.bench.synthetic import descriptor_fit


def test_descriptor_fit_of_a_copy_the_mean_and_a_shrunk_copy() -> None:
    rng = np.random.default_rng(0)
    image = rng.normal(3.0, 1.0, size=(500, 16))
    assert descriptor_fit(image, image.copy()) == pytest.approx((1.0, 1.0))
    mean = np.broadcast_to(image.mean(0), image.shape)
    r2, spread = descriptor_fit(image, mean)
    assert r2 == pytest.approx(0.0, abs=1e-12) and spread == pytest.approx(0.0, abs=1e-12)
    # halfway to the mean: the residual is half the deviation, so R^2 = 1 - 1/4, and the spread halves
    shrunk = image.mean(0) + 0.5 * (image - image.mean(0))
    assert descriptor_fit(image, shrunk) == pytest.approx((0.75, 0.5))
    # a copy of another sample's descriptor is worse than the mean
    assert descriptor_fit(image, image[::-1])[0] < 0


def _evaluation(r1: float, r1p: float):
    from model.eval.recall import Evaluation, MeanRecall

    return Evaluation(MeanRecall(np.array([r1, min(100.0, r1 + 10)]), r1p, 12, 537, 0), {})


def test_report_lists_each_cloud_seed_and_their_mean(tmp_path) -> None:
    from vxp.bench.synthetic import MODES, _runs_of, write_report

    assert _runs_of("vit-image", 0, [1, 2]) == [("vit-image", 0)]  # an image-only variant has no cloud stages
    seeds = {v: _runs_of(v, 0, [1]) for v in ("vxp", "global-only", "ortho-vxp", "vit-image")}
    assert seeds["vxp"] == [("vxp", 0), ("vxp-seed1", 1)]
    results = {
        "vxp": {m: _evaluation(20.0, 40.0) for m in MODES},
        "vxp-seed1": {m: _evaluation(30.0, 50.0) for m in MODES},
        "global-only": {m: _evaluation(10.0, 20.0) for m in MODES},
    }
    out = tmp_path / "report.md"
    write_report(out, results, {}, seeds, tmp_path, "vxp bench synthetic", None, ["global-only-seed1"])
    text = out.read_text()
    assert "| vxp | 2 | 25.0 / 45.0 |" in text  # the main table: the mean over the finished seeds
    assert "| vxp | 0 | 20.0 / 40.0 |" in text and "| vxp | 1 | 30.0 / 50.0 |" in text  # each seed's row
    assert "| global-only | 1 | 10.0 / 20.0 |" in text and "| global-only | 0 |" not in text  # one seed: no seed rows
    assert "Not trained yet (the study resumes where it stopped): global-only-seed1." in text


def test_report_only_trains_nothing(town, tmp_path) -> None:
    from vxp.cli import main

    out, runs = tmp_path / "synthetic.md", tmp_path / "runs"
    args = ["bench", "synthetic", "--data", str(town), "--runs", str(runs), "--out", str(out), "--cloud-seeds", "1"]
    assert main([*args, "--report-only", "--quiet"]) == 0
    assert not runs.exists()
    assert "Not trained yet (the study resumes where it stopped): vxp, vxp-seed1, global-only," in out.read_text()


def test_report_names_a_non_default_preset_and_rejects_an_unknown_one(town, tmp_path) -> None:
    from vxp.cli import main

    out = tmp_path / "synthetic.md"
    args = ["bench", "synthetic", "--data", str(town), "--runs", str(tmp_path / "runs"), "--out", str(out), "--quiet"]
    assert main([*args, "--preset", "cpu-wide", "--report-only"]) == 0
    text = out.read_text()
    assert text.startswith("# Synthetic-town benchmark (`cpu-wide` preset)") and "--seed 0 --preset cpu-wide`" in text
    assert main([*args, "--preset", "nope"]) != 0


def test_pictures_compare_the_variants_and_copy_the_vxp_run(tmp_path, monkeypatch) -> None:
    import vxp.bench.synthetic as bench
    from vxp.bench.synthetic import MODES, _runs_of, write_pictures, write_report

    drawn = {}
    draw = bench.plot_recall_panels
    monkeypatch.setattr(bench, "plot_recall_panels", lambda panels, *a: drawn.update(panels) or draw(panels, *a))

    seeds = {v: _runs_of(v, 0, [1]) for v in ("vxp", "global-only", "ortho-vxp", "vit-image")}
    results = {
        "vxp": {m: _evaluation(20.0, 40.0) for m in MODES},
        "vxp-seed1": {m: _evaluation(30.0, 50.0) for m in MODES},
        "global-only": {m: _evaluation(10.0, 20.0) for m in MODES},
        "vit-image": {"2D-2D": _evaluation(5.0, 10.0)},
    }
    runs = tmp_path / "runs"
    (runs / "vxp" / "eval").mkdir(parents=True)
    (runs / "vxp" / "eval" / "results.md").write_text("| mode |\n")
    (runs / "vxp" / "local").mkdir()
    (runs / "vxp" / "local" / "loss_curve.png").write_bytes(b"\x89PNG stand-in")
    out = tmp_path / "bench" / "synthetic.md"
    pictures = write_pictures(out.with_suffix(""), results, seeds, runs)
    folder = tmp_path / "bench" / "synthetic"
    # the comparison is drawn; of the VXP run's pictures, only the ones that exist are copied, byte for byte
    assert sorted(p.name for p in pictures) == ["recall_by_variant.png", "vxp_local_loss.png", "vxp_results.md"]
    assert (folder / "recall_by_variant.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # cross-modal curves are seed means; 2D-2D once per image network (global-only reuses VXP's)
    assert list(drawn) == list(MODES) and list(drawn["2D-3D"]) == ["vxp", "global-only"]
    assert drawn["2D-3D"]["vxp"][0] == pytest.approx(25.0) and list(drawn["2D-2D"]) == ["vxp", "vit-image"]
    assert drawn["2D-2D"]["vxp"][0] == pytest.approx(20.0)  # the study seed's image network, not a mean
    assert (folder / "vxp_local_loss.png").read_bytes() == b"\x89PNG stand-in"
    write_report(out, results, {}, seeds, runs, "vxp bench synthetic", None, [], pictures=pictures)
    text = out.read_text()
    assert "![recall_by_variant](synthetic/recall_by_variant.png)" in text
    assert "\n[vxp_results.md](synthetic/vxp_results.md)\n" in text
    # nothing trained: no pictures, and no picture section in the report
    assert write_pictures(tmp_path / "empty", {}, seeds, tmp_path / "none") == []
    assert not (tmp_path / "empty").exists()


def test_held_out_towns_have_each_variants_mean_each_town_and_seed_and_vxps_conditions() -> None:
    from model.eval.recall import Evaluation, MeanRecall
    from vxp.bench.synthetic import MODES, _runs_of, held_out_lines

    def evaluation(r1: float) -> Evaluation:
        mean = MeanRecall(np.array([r1, r1 + 5]), r1 + 10, 12, 100, 0)
        return Evaluation(mean, {("night", "day"): MeanRecall(np.array([r1 / 2, r1]), r1, 3, 25, 0)})

    seeds = {v: _runs_of(v, 0, [1]) for v in ("vxp", "global-only")}
    towns = {100: {"vxp": {m: evaluation(20.0) for m in MODES}, "vxp-seed1": {m: evaluation(30.0) for m in MODES},
                   "global-only": {m: evaluation(10.0) for m in MODES}},
             101: {"vxp": {m: evaluation(40.0) for m in MODES}, "vxp-seed1": {m: evaluation(50.0) for m in MODES}}}
    text = "\n".join(held_out_lines("Held-out test towns", "note", towns, seeds))
    assert "| vxp | 2 x 2 | 35.0 / 45.0 |" in text  # the mean over both towns and both seeds
    assert "| global-only | 1 x 1 | 10.0 / 20.0 |" in text
    assert "| vxp | 0 | 100 | 20.0 / 30.0 |" in text and "| vxp | 1 | 101 | 50.0 / 60.0 |" in text
    assert "| global-only | 0 | 100 | 10.0 / 20.0 |" in text and "| global-only | 0 | 101 |" not in text
    assert "| night -> day | 17.5 / 35.0 |" in text  # VXP's condition pair, averaged over the four evaluations
    assert held_out_lines("t", "n", {}, seeds) == []


def test_held_out_picture_averages_towns_and_seeds(tmp_path, monkeypatch) -> None:
    import vxp.bench.synthetic as bench
    from vxp.bench.synthetic import MODES, _runs_of, write_pictures

    drawn = {}
    draw = bench.plot_recall_panels
    monkeypatch.setattr(bench, "plot_recall_panels",
                        lambda panels, path, *a: drawn.update({path.name: panels}) or draw(panels, path, *a))
    seeds = {v: _runs_of(v, 0, [1]) for v in ("vxp", "global-only")}
    results = {"vxp": {m: _evaluation(20.0, 40.0) for m in MODES}}
    towns = {100: {"vxp": {m: _evaluation(10.0, 20.0) for m in MODES},
                   "vxp-seed1": {m: _evaluation(20.0, 30.0) for m in MODES},
                   "global-only": {m: _evaluation(5.0, 10.0) for m in MODES}},
             101: {"vxp": {m: _evaluation(30.0, 40.0) for m in MODES}}}
    pictures = write_pictures(tmp_path / "synthetic", results, seeds, tmp_path / "runs", towns)
    assert [p.name for p in pictures] == ["recall_by_variant.png", "recall_held_out.png"]
    held_out = drawn["recall_held_out.png"]
    assert held_out["2D-3D"]["vxp"][0] == pytest.approx(20.0)  # (10 + 20 + 30) / 3
    assert held_out["2D-3D"]["global-only"][0] == pytest.approx(5.0)
    assert held_out["2D-2D"]["vxp"][0] == pytest.approx(20.0)  # the study seed's image network over both towns
    assert "global-only" not in held_out["2D-2D"]  # it reuses VXP's image network


def test_condition_pairs_without_evaluated_queries_have_no_row() -> None:
    from model.eval.recall import Evaluation, MeanRecall
    from vxp.bench.synthetic import MODES, condition_rows

    nan = np.array([np.nan, np.nan])
    by_condition = {("day", "day"): MeanRecall(nan, float("nan"), 0, 0, 300),  # two towns' day runs: no shared place
                    ("night", "day"): MeanRecall(np.array([10.0, 20.0]), 30.0, 1, 300, 0)}
    evaluation = Evaluation(MeanRecall(np.array([10.0, 20.0]), 30.0, 1, 300, 0), by_condition)
    text = "\n".join(condition_rows([dict.fromkeys(MODES, evaluation)]))
    assert "| night -> day | 10.0 / 30.0 |" in text
    assert "day -> day" not in text and "n/a" not in text


def test_several_training_towns_are_merged_and_held_out_towns_evaluated_whole(town, trained, tmp_path) -> None:
    import argparse
    import shutil

    from model.data.format import read_dataset
    from vxp.bench.synthetic import evaluate_towns, training_data

    data = tmp_path / "town-small"
    shutil.copytree(town, data)
    shutil.copytree(town, tmp_path / "town-small-seed5")
    folder, seconds = training_data(data, [0, 5], 0, progress=False)
    assert folder == tmp_path / "town-small-train-0-5" and seconds is None  # both towns exist: nothing generated
    merged = read_dataset(folder)
    assert len(merged) == 2 * len(read_dataset(data)) and merged.runs[0].startswith("town-small_")
    assert training_data(data, [0], 0, progress=False)[0] == data

    runs = tmp_path / "runs"
    shutil.copytree(trained, runs / "vxp")
    args = argparse.Namespace(data=data, seed=0, runs=runs)
    results = evaluate_towns(args, [5], {"vxp": [("vxp", 0), ("vxp-seed1", 1)]}, progress=False, device="cpu")
    assert list(results[5]) == ["vxp"]  # the unfinished seed is not evaluated
    evaluation = results[5]["vxp"]["2D-3D"]
    # every sample of a run is a query: the queries evaluated are all samples with a positive in the other run
    in_regions = read_dataset(data)
    assert evaluation.mean.num_evaluated > 0
    assert (runs / "vxp" / "eval" / "town-seed5" / "results.json").is_file()
    assert results[5]["vxp"]["2D-3D"].mean.num_evaluated > len(in_regions.samples) // 4


def test_each_baseline_trains_with_its_methods_preset_for_the_studys() -> None:
    from model.errors import VxpError
    from vxp.bench.synthetic import VARIANTS, variant_preset

    assert variant_preset(VARIANTS["global-only"], "cpu-towns") == "cpu-towns"
    assert variant_preset(VARIANTS["cattaneo"], "cpu") == "cattaneo-cpu"
    assert variant_preset(VARIANTS["liploc"], "cpu-towns") == "liploc-cpu-towns"
    assert variant_preset(VARIANTS["liploc"], "paper") == "liploc"
    with pytest.raises(VxpError, match=r"expected model/presets/cattaneo-cpu-wide\.yaml"):
        variant_preset(VARIANTS["cattaneo"], "cpu-wide")


def test_a_baseline_reuses_the_vxp_teacher_only_when_it_is_the_same(town, trained, tmp_path) -> None:
    import shutil

    from model.data.format import read_dataset
    from tests.model.test_baselines import TINY_CATTANEO
    from vxp.bench.synthetic import _train, own_image_network

    runs = tmp_path / "runs"
    shutil.copytree(trained, runs / "vxp")
    dataset = read_dataset(town)
    stages = ("image", "global")
    _train(runs / "cattaneo", dataset, "cattaneo-cpu", TINY_CATTANEO, stages, runs / "vxp", town, 0, False, "cpu")
    assert not own_image_network("cattaneo", runs)  # the same image network and schedule: VXP's, copied
    shutil.rmtree(runs / "cattaneo")
    other = [*TINY_CATTANEO, "train_image.epochs=1"]  # another schedule: its own teacher
    _train(runs / "cattaneo", dataset, "cattaneo-cpu", other, stages, runs / "vxp", town, 0, False, "cpu")
    assert own_image_network("cattaneo", runs) and (runs / "cattaneo" / "global" / "model.pt").is_file()


def test_encode_times_are_measured_and_reported(town, trained, tmp_path) -> None:
    from model.data.format import read_dataset
    from vxp.bench.synthetic import MODES, _runs_of, encode_times, write_report

    times = encode_times(trained, read_dataset(town), samples=3)
    assert len(times) == 2 and all(np.isfinite(ms) and ms >= 0 for ms in times)  # what they are is the machine's
    seeds = {"vxp": _runs_of("vxp", 0, [])}
    out = tmp_path / "report.md"
    write_report(out, {"vxp": {m: _evaluation(20.0, 40.0) for m in MODES}}, {}, seeds, tmp_path, "cmd", None, [],
                 encode_ms={"vxp": (12.34, 567.89)})
    assert "| vxp | 12.3 | 567.9 |" in out.read_text()
