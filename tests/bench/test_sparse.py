"""`vxp bench sparse`: every sparse layer of a preset's voxel network timed on both backends, forward and backward,
on a real KITTI scan; spconv is a dev dependency, so the test fails, not skips, without it."""

from __future__ import annotations

import argparse
import re

import pytest
import torch

from vxp.bench import sparse
from vxp.cli import main

CPU_LAYERS = ("conv_input.0", "encoder1.0", "encoder2_down", "encoder2.0", "encoder3_down", "encoder3.0", "conv_out")


@pytest.mark.slow
def test_the_report_times_every_layer_of_the_stack_on_both_backends(tmp_path) -> None:
    threads = torch.get_num_threads()
    out = tmp_path / "sparse.md"
    try:
        assert main(["bench", "sparse", "--presets", "cpu", "--repeats", "1", "--out", str(out)]) == 0
    finally:
        torch.set_num_threads(threads)
    rows = [line for line in out.read_text().splitlines() if line.startswith("| ") and "---" not in line][1:]
    assert [r.split("|")[1].split(":")[0].strip() for r in rows[:-1]] == list(CPU_LAYERS)
    timed = r"\d+\.\d\d \| \d+\.\d\d \| \d+\.\d\dx"  # ours, spconv, ratio (the arithmetic: the test below)
    for row in rows[:-1]:  # every layer timed forward and forward + backward on both backends
        assert re.fullmatch(rf"\| [^|]+ \| \d+ \| {timed} \| {timed} \|", row), row
    assert rows[0].split("|")[1].strip().endswith("(builds the pairs)")
    assert rows[-1].startswith("| network forward")


def test_the_report_s_ratio_is_ours_over_spconv_and_nan_is_a_dash() -> None:
    rows = [sparse.Row("encoder1.0", "1200", (3.0, 9.0), (1.5, 12.0)), sparse.Row("network forward", "-",
                                                                              (2.5, float("nan")), (5.0, float("nan")))]
    args = argparse.Namespace(presets=["cpu"], scans=1, repeats=3, threads=1)
    lines = sparse.report({"cpu": (rows, "voxels 0.8 m")}, args, "a machine").splitlines()
    assert "| encoder1.0 | 1200 | 3.00 | 1.50 | 2.00x | 9.00 | 12.00 | 0.75x |" in lines
    assert "| network forward | - | 2.50 | 5.00 | 0.50x | - | - | - |" in lines
    assert "## Preset `cpu` (voxels 0.8 m)" in lines


def test_bad_counts_are_refused(tmp_path, capsys) -> None:
    assert main(["bench", "sparse", "--repeats", "0", "--out", str(tmp_path / "x.md")]) == 2
    assert capsys.readouterr().err.strip() == "vxp bench: error: --repeats and --threads must be at least 1"
    assert not (tmp_path / "x.md").exists()
