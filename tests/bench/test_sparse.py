"""`vxp bench sparse`: every sparse layer of a preset's voxel network timed on both backends, forward and backward,
on a real KITTI scan; spconv is a dev dependency, so the test fails, not skips, without it."""

from __future__ import annotations

import pytest
import torch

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
    for row in rows[:-1]:
        cells = [c.strip() for c in row.split("|")[1:-1]]
        ours_fwd, theirs_fwd, ratio = float(cells[2]), float(cells[3]), float(cells[4].rstrip("x"))
        assert ours_fwd > 0 and theirs_fwd > 0 and ratio == pytest.approx(ours_fwd / theirs_fwd, rel=0.02), row
        assert float(cells[5]) > ours_fwd * 0.5 and float(cells[6]) > 0, row  # forward + backward
    assert rows[0].split("|")[1].strip().endswith("(builds the pairs)")
    assert rows[-1].startswith("| network forward")


def test_bad_counts_are_refused(tmp_path, capsys) -> None:
    assert main(["bench", "sparse", "--repeats", "0", "--out", str(tmp_path / "x.md")]) == 2
    assert capsys.readouterr().err.strip() == "vxp bench: error: --repeats and --threads must be at least 1"
    assert not (tmp_path / "x.md").exists()
