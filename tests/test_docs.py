"""The docs read as reports: no prose line over 120 characters and no paragraph over 8 lines.

A paragraph is a run of consecutive non-blank lines outside code fences that are neither table rows nor headings;
a list item starts a new one. Tables and fenced code are exempt from the line length.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [
    ROOT / "README.md",
    ROOT / "CHANGELOG.md",
    ROOT / "pretrained" / "README.md",
    *sorted(ROOT.glob("docs/**/*.md")),
]
MAX_LINE, MAX_PARAGRAPH = 120, 8
LIST_ITEM = re.compile(r"\s*([-*+]|\d+[.)])\s")


def problems(text: str) -> list[str]:
    """'line N: ...' for each prose line over MAX_LINE characters and each paragraph over MAX_PARAGRAPH lines."""
    found, fence, start, size = [], False, 0, 0

    def end_paragraph():
        if size > MAX_PARAGRAPH:
            found.append(f"line {start}: paragraph of {size} lines (at most {MAX_PARAGRAPH})")

    for number, line in enumerate(text.splitlines(), 1):
        stripped = line.strip()
        if stripped.startswith(("```", "~~~")):
            end_paragraph()
            fence, size = not fence, 0
            continue
        if fence or stripped.startswith("|"):
            end_paragraph()
            size = 0
            continue
        if len(line) > MAX_LINE:
            found.append(f"line {number}: {len(line)} characters (at most {MAX_LINE})")
        if not stripped or stripped.startswith("#"):
            end_paragraph()
            size = 0
        elif size == 0 or LIST_ITEM.match(line):
            end_paragraph()
            start, size = number, 1
        else:
            size += 1
    end_paragraph()
    return found


@pytest.mark.parametrize("doc", DOCS, ids=lambda path: str(path.relative_to(ROOT)))
def test_doc_has_no_long_line_or_paragraph(doc):
    found = problems(doc.read_text(encoding="utf-8"))
    assert not found, f"{doc.relative_to(ROOT)}:\n" + "\n".join(found)


def test_the_rules_count_as_documented():
    text = "\n".join(["# " + "h" * 130, "", *["x"] * 9, "", "| " + "t" * 130, "```", "c" * 130, "```", "- a", "  b"])
    assert problems(text) == ["line 1: 132 characters (at most 120)", "line 3: paragraph of 9 lines (at most 8)"]
    assert problems("\n".join(["- item"] + ["  more"] * 7 + ["- next"] * 3)) == []
