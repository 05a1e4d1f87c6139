from pathlib import Path

from common.report import NOTES_BEGIN, NOTES_END, relative
from vxp.cli import main


def test_writes_a_row_per_variant_and_the_bf16_error_and_a_rerun_keeps_the_notes(town: Path, tmp_path: Path) -> None:
    out = tmp_path / "training.md"  # a report of an earlier run: a stale generated line, then written notes
    notes = f"{NOTES_BEGIN}\n## Analysis\n\nWritten by hand: bf16 1.56x.\n\n| a | table |\n|---|---|\n{NOTES_END}\n"
    out.write_text(f"# Training steps\n\nA stale generated line.\n\n{notes}")
    assert main(["bench", "training", "--data", str(town), "--batch", "2", "--rounds", "2", "--out", str(out)]) == 0
    report = out.read_text()
    rows = [line for line in report.splitlines() if line.startswith(("| fp32 |", "| bf16 |"))]
    assert [row.split("|")[1:3] for row in rows] == [
        [" fp32 ", " 1 "], [" bf16 ", " 1 "], [" fp32 ", " 2 "], [" bf16 ", " 2 "]
    ]
    assert "relative L2 error 0.0" in report and "gradients 0.9" in report
    assert report.endswith(f"\n\n{notes}") and "A stale generated line." not in report
    assert "| fp32 | 1 |" in report.split(NOTES_BEGIN)[0]
    # the command as typed at the repository's root, without the machine's absolute paths
    assert f"`vxp bench training --data {relative(town)} --preset cpu --out {relative(out)}`" in report
    assert not [word for line in report.splitlines() if "vxp bench" in line for word in line.split() if word[0] == "/"]


def test_refuses_a_folder_that_is_not_a_dataset(tmp_path: Path, capsys) -> None:
    assert main(["bench", "training", "--data", str(tmp_path), "--out", str(tmp_path / "r.md")]) == 2
    assert "is not a place dataset" in capsys.readouterr().err
