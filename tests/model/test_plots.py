import csv

import numpy as np
import pytest
from PIL import Image

from model.data.format import Thresholds
from model.errors import VxpError
from model.eval.plots import (
    plot_pair_on_trajectory,
    plot_recall_curves,
    plot_recall_panels,
    plot_retrievals_on_trajectory,
)
from model.eval.recall import RunSamples, evaluate_run_pairs
from model.train.loss_curve import plot_loss_curve, smooth

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _assert_png(path, min_size=(200, 200)):
    assert path.is_file() and path.stat().st_size > 0
    assert path.read_bytes()[:8] == PNG_MAGIC
    with Image.open(path) as im:
        im.verify()
    with Image.open(path) as im:
        assert im.size[0] >= min_size[0] and im.size[1] >= min_size[1]
        # not a blank canvas: something was drawn
        assert len(np.unique(np.asarray(im.convert("L")))) > 2


def test_recall_curves_png(tmp_path):
    curves = {"2D-3D": np.linspace(40, 90, 25), "3D-2D": np.linspace(30, 85, 25)}
    out = plot_recall_curves(curves, tmp_path / "plots" / "recall.png", title="VXP on the synthetic town")
    _assert_png(out)


def test_recall_curves_bad_input(tmp_path):
    with pytest.raises(VxpError, match="results are empty"):
        plot_recall_curves({}, tmp_path / "r.png")
    with pytest.raises(VxpError, match="'2D-2D'"):
        plot_recall_curves({"2D-2D": []}, tmp_path / "r.png")
    assert not (tmp_path / "r.png").exists()


def test_loss_curve_from_csv_and_rows(tmp_path):
    csv_path = tmp_path / "losses.csv"
    with csv_path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["step", "epoch", "loss", "batch_size"])
        for s in range(50):
            w.writerow([s, s // 10, 1.0 / (1 + s) + 0.05 * np.sin(s), 16])
    _assert_png(plot_loss_curve(csv_path, tmp_path / "loss.png"))
    rows = [{"it": i, "local": 2.0 - 0.01 * i} for i in range(20)]
    _assert_png(plot_loss_curve(rows, tmp_path / "loss2.png", step_key="it", loss_key="local"))


def test_loss_curve_bad_input(tmp_path):
    with pytest.raises(VxpError, match="not found"):
        plot_loss_curve(tmp_path / "missing.csv", tmp_path / "x.png")
    empty = tmp_path / "empty.csv"
    empty.write_text("step,loss\n")
    with pytest.raises(VxpError, match="no loss rows"):
        plot_loss_curve(empty, tmp_path / "x.png")
    with pytest.raises(VxpError, match=r"missing column.*loss"):
        plot_loss_curve([{"step": 1, "total": 2.0}], tmp_path / "x.png")
    with pytest.raises(VxpError, match="non-numeric"):
        plot_loss_curve([{"step": 1, "loss": "abc"}], tmp_path / "x.png")


def test_smoothing_is_debiased_ema():
    assert smooth(np.array([2.0, 2.0, 2.0])).tolist() == pytest.approx([2.0, 2.0, 2.0])
    s = smooth(np.array([0.0, 10.0]), weight=0.5)
    assert s[0] == 0.0 and s[1] == pytest.approx((0.5 * 0.0 * 0.5 + 0.5 * 10.0) / 0.75)


def test_retrievals_on_trajectory(tmp_path):
    t = np.linspace(0, 2 * np.pi, 80)
    db = np.stack([100 * np.sin(t), 100 * np.cos(t)], axis=1)
    q = db[::8] + 2.0
    hit = np.arange(len(q)) % 3 != 0
    retrieved = np.where(hit[:, None], q, db[0])
    _assert_png(plot_retrievals_on_trajectory(db, q, hit, tmp_path / "traj.png", retrieved_xy=retrieved))
    with pytest.raises(VxpError, match="no queries"):
        plot_retrievals_on_trajectory(db, np.zeros((0, 2)), np.zeros(0, bool), tmp_path / "t.png")
    with pytest.raises(VxpError, match="hit flags"):
        plot_retrievals_on_trajectory(db, q, hit[:-1], tmp_path / "t.png")


def test_pair_on_trajectory_from_evaluation(tmp_path):
    xy = np.stack([np.arange(10) * 50.0, np.zeros(10)], axis=1)
    query = xy[:, 0] >= 200
    runs = {r: RunSamples(xy, np.zeros(10), np.arange(10.0), query, c) for r, c in (("a", "day"), ("b", "night"))}
    desc = {"a": xy[:, :1] / 50.0, "b": xy[:, :1] / 50.0 + 0.1}
    ev = evaluate_run_pairs(desc, desc, runs, Thresholds(positive_m=20.0), progress=False)
    _assert_png(plot_pair_on_trajectory(ev.pairs[0], runs, tmp_path / "pair.png"))


def test_recall_panels_png(tmp_path):
    panels = {mode: {"vxp": np.linspace(40, 90, 25), "global-only": np.linspace(20, 70, 25)}
              for mode in ("2D-3D", "3D-2D", "3D-3D")}
    _assert_png(plot_recall_panels(panels, tmp_path / "panels.png", "variants"), min_size=(800, 600))
    with pytest.raises(VxpError, match="results are empty"):
        plot_recall_panels({}, tmp_path / "p.png", "variants")
    with pytest.raises(VxpError, match="'vxp'"):
        plot_recall_panels({"2D-3D": {"vxp": []}}, tmp_path / "p.png", "variants")
    assert not (tmp_path / "p.png").exists()
