"""What the project cites, it holds: every `docs/reference.md#section` cited in a tracked file (code, presets,
docs, reports, README) names a section of docs/reference.md, and nothing cites the reference notes by another
name that the repository does not hold."""

from __future__ import annotations

import re

from tests.repository import REPOSITORY, tracked_files

DOCUMENT = "docs/reference.md"
CITATION = re.compile(r"docs/reference\.md#([A-Za-z0-9_-]+)")
TEXT = (".py", ".yaml", ".yml", ".md", ".sh", ".toml", ".txt")
THIS = "tests/test_reference.py"


def anchor(heading: str) -> str:
    """A Markdown heading's anchor, as GitHub makes it: lower case, punctuation dropped, spaces to hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def sections(markdown: str) -> set[str]:
    return {anchor(m.group(1)) for m in re.finditer(r"^#{1,6} (.+)$", markdown, re.MULTILINE)}


def missing(text: str, known: set[str]) -> list[str]:
    """The cited sections of `text` that `known` lacks, in order."""
    return [m.group(1) for m in CITATION.finditer(text) if m.group(1) not in known]


def test_every_cited_section_of_the_reference_exists() -> None:
    known = sections((REPOSITORY / DOCUMENT).read_text())
    assert {"image-network", "optimisers", "kitti-odometry", "vivid", "lip-loc", "cattaneo-et-al"} <= known
    cited, found = 0, []
    for name in tracked_files():
        if name.endswith(TEXT) and name != THIS:
            text = (REPOSITORY / name).read_text(errors="replace")
            cited += len(CITATION.findall(text))
            found += [f"{name}: {DOCUMENT}#{section}" for section in missing(text, known)]
            if "vxp-reference" in text:
                found.append(f"{name}: cites vxp-reference.md, which the repository does not hold")
    assert cited >= 20
    assert found == [], "\n".join(found)


def test_the_check_finds_a_section_the_document_lacks() -> None:
    known = sections("# Title\n\n## Image network\n\n### Cattaneo et al.\n\n## ViViD++\n")
    assert known == {"title", "image-network", "cattaneo-et-al", "vivid"}
    text = "see docs/reference.md#image-network and docs/reference.md#vivid, not docs/reference.md#image-networks"
    assert missing(text, known) == ["image-networks"]
