"""Markdown reports: the tables every benchmark driver and `vxp eval` write, the command line a report names, and
the report file itself, whose hand-written notes survive a rerun of its driver.

A report file is two parts. The driver writes the generated part (its figures) whole on every run; below it,
between the lines NOTES_BEGIN and NOTES_END, is the notes section: analysis written by hand, which `write_report`
copies from the file already there into the new one unchanged. A report written for the first time gets an empty
notes section, so its reader sees where the analysis goes. A file whose notes section is opened and not closed, or
given twice, is refused (nothing is written) rather than have its text lost.

It imports nothing of the project but common/, so `model`, `export`, `service` and `vxp` may all import it.
"""

from __future__ import annotations

import os
import shlex
from collections.abc import Iterable, Sequence
from pathlib import Path

from common.fsio import write_atomic

NOTES_BEGIN = "<!-- notes: written by hand; a rerun of the driver keeps everything up to /notes -->"
NOTES_END = "<!-- /notes -->"
REPOSITORY = Path(__file__).resolve().parents[1]
ALIGN = {"l": "---", "r": "---:"}


def table(headers: Sequence[str], rows: Iterable[Sequence[object]], align: str = "") -> list[str]:
    """A Markdown table's lines: the header row, the rule, then one line per row (a cell is written as str(cell)).
    `align` gives a column's alignment by letter, `l` (left, the default) or `r` (right), e.g. "lrr"; columns past
    its end are left-aligned."""
    if set(align) - set(ALIGN) or len(align) > len(headers):
        raise ValueError(f"alignment {align!r}: one letter of {'/'.join(ALIGN)} per column, at most {len(headers)}")
    rule = [ALIGN[a] for a in align.ljust(len(headers), "l")]
    lines = [_row(headers), "|" + "|".join(rule) + "|"]
    for row in rows:
        if len(row) != len(headers):
            raise ValueError(f"a table row has {len(row)} cells for {len(headers)} columns: {row!r}")
        lines.append(_row(row))
    return lines


def _row(cells: Sequence[object]) -> str:
    return "| " + " | ".join(map(str, cells)) + " |"


def command(*parts: object) -> str:
    """A command line as a reader types it at the repository root: a path part (os.PathLike) is written relative
    to the repository (whatever folder the driver ran from) and quoted for the shell; a str part is written as
    given; any other part as str(part). Example: command("vxp bench jpeg", args.artifacts, "--out", args.out)."""
    return " ".join(shlex.quote(relative(part)) if isinstance(part, os.PathLike) else str(part) for part in parts)


def relative(path: os.PathLike | str) -> str:
    """`path` (relative to the working folder, or absolute) written relative to the repository root."""
    return Path(os.path.relpath(Path(path).resolve(), REPOSITORY)).as_posix()


def notes(text: str) -> str:
    """The notes section of a report's text, markers included; empty markers if it has none."""
    begin = [i for i, line in enumerate(text.splitlines()) if line == NOTES_BEGIN]
    end = [i for i, line in enumerate(text.splitlines()) if line == NOTES_END]
    if not begin and not end:
        return f"{NOTES_BEGIN}\n{NOTES_END}\n"
    if len(begin) != 1 or len(end) != 1 or end[0] < begin[0]:
        raise ValueError(f"a report's notes section is one block from {NOTES_BEGIN!r} to {NOTES_END!r}")
    return "\n".join(text.splitlines()[begin[0]:end[0] + 1]) + "\n"


def write_report(path: Path, generated: str | Sequence[str]) -> str:
    """Write the report at `path`: the generated text (a str, or its lines), then the notes section of the file
    already there (read before anything is written; see the module's docstring). Returns the text written."""
    if not isinstance(generated, str):
        generated = "\n".join(generated)
    kept = notes(path.read_text(encoding="utf-8")) if path.is_file() else notes("")
    text = generated.rstrip("\n") + "\n\n" + kept
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, text.encode("utf-8"))
    return text
