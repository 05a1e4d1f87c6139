"""common/report.py: Markdown tables, commands written relative to the repository, and reports whose notes section
survives the driver's rewrite."""

from __future__ import annotations

from pathlib import Path

import pytest

from common.report import NOTES_BEGIN, NOTES_END, REPOSITORY, command, relative, table, write_report


def test_a_table_has_its_header_rule_and_rows_with_each_columns_alignment() -> None:
    assert table(["name", "ms", "x"], [["a", 1.5, None], ["b", "2", 3]], align="lr") == [
        "| name | ms | x |",
        "|---|---:|---|",
        "| a | 1.5 | None |",
        "| b | 2 | 3 |",
    ]
    assert table(["only"], []) == ["| only |", "|---|"]


@pytest.mark.parametrize("align", ["lc", "lrrr"])
def test_an_alignment_letter_or_column_too_many_is_refused(align: str) -> None:
    with pytest.raises(ValueError, match="alignment"):
        table(["a", "b", "c"], [], align=align)


def test_a_row_of_another_width_is_refused() -> None:
    with pytest.raises(ValueError, match="2 cells for 3 columns"):
        table(["a", "b", "c"], [["1", "2"]])


def test_paths_are_written_relative_to_the_repository_from_any_folder(tmp_path: Path, monkeypatch) -> None:
    inside = REPOSITORY / "data" / "town small"
    monkeypatch.chdir(tmp_path)  # a driver started elsewhere: relative paths are the working folder's
    assert command("vxp bench jpeg", inside, "--out", Path("r.md"), "--repeats", 3) == (
        f"vxp bench jpeg 'data/town small' --out {relative(tmp_path / 'r.md')} --repeats 3")
    assert not relative(tmp_path / "r.md").startswith("/")
    assert relative(REPOSITORY / "benchmarks" / "x.md") == "benchmarks/x.md"
    monkeypatch.chdir(REPOSITORY / "benchmarks")
    assert relative(Path("x.md")) == "benchmarks/x.md"
    assert command("--sizes", "640x480 1280x960") == "--sizes 640x480 1280x960"  # a str is written as given


def test_a_new_report_gets_an_empty_notes_section(tmp_path: Path) -> None:
    out = tmp_path / "sub" / "r.md"
    text = write_report(out, ["# R", "", "| a |", "|---|"])
    assert out.read_text() == text == f"# R\n\n| a |\n|---|\n\n{NOTES_BEGIN}\n{NOTES_END}\n"


def test_a_rewrite_replaces_the_generated_part_and_keeps_the_notes(tmp_path: Path) -> None:
    out = tmp_path / "r.md"
    notes = f"{NOTES_BEGIN}\n## Analysis\n\nWritten by hand: 3.4x.\n\n- a list\n{NOTES_END}\n"
    out.write_text(f"# Old\n\nstale figure 1.0\n\n{notes}")
    write_report(out, "# New\n\nfigure 2.0\n")
    assert out.read_text() == f"# New\n\nfigure 2.0\n\n{notes}"
    write_report(out, "# Newer\n")
    assert out.read_text() == f"# Newer\n\n{notes}"


def test_a_report_without_notes_is_rewritten_whole(tmp_path: Path) -> None:
    out = tmp_path / "r.md"
    out.write_text("# Old\n")
    write_report(out, "# New")
    assert out.read_text() == f"# New\n\n{NOTES_BEGIN}\n{NOTES_END}\n"


@pytest.mark.parametrize("broken", [f"{NOTES_BEGIN}\ntext\n", f"{NOTES_END}\n{NOTES_BEGIN}\n",
                                    f"{NOTES_BEGIN}\n{NOTES_END}\n{NOTES_BEGIN}\n{NOTES_END}\n"])
def test_a_notes_section_that_is_not_one_closed_block_is_refused_and_the_file_kept(tmp_path: Path, broken: str) -> None:
    out = tmp_path / "r.md"
    out.write_text(broken)
    with pytest.raises(ValueError, match="one block"):
        write_report(out, "# New")
    assert out.read_text() == broken
