"""`vxp bench sensitivity`: trajectory thinning by distance travelled, the sampling study on a trained run (more
positives per query at a shorter interval), and the report with its pictures."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from model.errors import VxpError
from vxp.bench.sensitivity import method_runs, thinned


def test_thinning_keeps_one_sample_per_interval_travelled() -> None:
    xy = np.stack([np.arange(0, 50, 5.0), np.zeros(10)], axis=1)  # a straight run sampled every 5 m
    assert thinned(xy, 5.0).tolist() == list(range(10))
    assert thinned(xy, 20.0).tolist() == [0, 4, 8]
    assert thinned(xy, 20.0, start_m=5.0).tolist() == [1, 5, 9]  # the database's start offset
    assert thinned(xy, 12.0).tolist() == [0, 3, 6, 9]  # the next sample at or past 12 m from the last kept
    with pytest.raises(VxpError, match="interval must be positive"):
        thinned(xy, 0.0)


def test_runs_are_grouped_by_label() -> None:
    assert method_runs(["runs/vxp", "LIP-Loc=runs/liploc,runs/liploc-seed1"]) == {
        "vxp": [Path("runs/vxp")], "LIP-Loc": [Path("runs/liploc"), Path("runs/liploc-seed1")]}
    with pytest.raises(VxpError, match="expected RUN or LABEL=RUN"):
        method_runs(["VXP="])
    with pytest.raises(VxpError, match="given twice"):
        method_runs(["runs/a/vxp", "runs/b/vxp"])


def test_sampling_study_and_report(town, trained, tmp_path) -> None:
    from model.data.format import read_dataset
    from vxp.bench.sensitivity import sampling_study
    from vxp.cli import main

    rows = sampling_study(trained, read_dataset(town), [5.0, 20.0], database_offset_m=5.0, progress=False)
    assert [r.interval_m for r in rows] == [5.0, 20.0]
    assert rows[0].positives_per_query > rows[1].positives_per_query > 0  # a longer interval: fewer positives
    assert all(0 <= r.recall[m][0] <= 100 for r in rows for m in ("2D-3D", "3D-2D"))
    out = tmp_path / "sensitivity.md"
    assert main(["bench", "sensitivity", "--runs", f"two seeds={trained},{trained}", str(trained), "--dataset",
                 str(town), str(town), "--intervals", "5", "20", "--offset-towns", str(town), "--out", str(out),
                 "--quiet"]) == 0
    text = out.read_text()
    assert "## (b) Camera-LiDAR offset" in text
    # the same run twice on the same town twice: the mean equals the run's own figures
    row = rows[1]
    cells = " | ".join(f"{row.recall[m][0]:.1f} / {row.recall[m][1]:.1f}" for m in ("2D-3D", "3D-2D"))
    assert f"| two seeds | 20 | {cells} |" in text and f"| {trained.name} | 20 | {cells} |" in text
    assert (tmp_path / "sensitivity" / "sampling.png").read_bytes()[:4] == b"\x89PNG"
    assert (tmp_path / "sensitivity" / "offset.png").is_file()
