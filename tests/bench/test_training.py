from pathlib import Path

from vxp.cli import main


def test_writes_a_row_per_variant_and_the_bf16_error(town: Path, tmp_path: Path) -> None:
    out = tmp_path / "training.md"
    assert main(["bench", "training", "--data", str(town), "--batch", "2", "--rounds", "2", "--out", str(out)]) == 0
    report = out.read_text()
    rows = [line for line in report.splitlines() if line.startswith(("| fp32 |", "| bf16 |"))]
    assert [row.split("|")[1:3] for row in rows] == [[" fp32 ", " 1 "], [" bf16 ", " 1 "], [" fp32 ", " 2 "], [" bf16 ", " 2 "]]
    assert "relative L2 error 0.0" in report and "gradients 0.9" in report


def test_refuses_a_folder_that_is_not_a_dataset(tmp_path: Path, capsys) -> None:
    assert main(["bench", "training", "--data", str(tmp_path), "--out", str(tmp_path / "r.md")]) == 2
    assert "is not a place dataset" in capsys.readouterr().err
