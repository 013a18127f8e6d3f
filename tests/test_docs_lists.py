"""Lists in the docs render as lists: Python-Markdown (MkDocs) starts a list only after a blank line, so a list
right under a line of text renders inline, as one paragraph, and ``mkdocs build --strict`` does not see it.
The check reads the Markdown as Python-Markdown does: a block of lines that opens with text is a paragraph,
and a list marker at the left margin inside it is a list that will not render."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LIST_ITEM = re.compile(r"^(?:[-*+]|\d+\.)\s")
NOT_PARAGRAPH = re.compile(r"^(?:\s|#|\||<|>|```|!\[|[-*+]\s|\d+\.\s)")


def inline_lists(text: str) -> list[int]:
    """1-based line numbers of list items that open inside a paragraph (no blank line before the list)."""
    found, in_fence, block_is_paragraph = [], False, False
    previous_blank = True
    for number, line in enumerate(text.splitlines(), start=1):
        if line.startswith("```"):
            in_fence = not in_fence
            previous_blank, block_is_paragraph = False, False
            continue
        if in_fence:
            continue
        if not line.strip():
            previous_blank, block_is_paragraph = True, False
            continue
        if previous_blank:
            block_is_paragraph = not NOT_PARAGRAPH.match(line)
        elif block_is_paragraph and LIST_ITEM.match(line):
            found.append(number)
            block_is_paragraph = False  # one report per list
        previous_blank = False
    return found


def test_the_check_finds_a_list_under_a_line_of_text_and_nothing_else():
    text = "Some text:\n- one\n- two\n\nText.\n\n- a list\n- after a blank\n\n```\nx:\n- not markdown\n```\n" \
           "- item\n  continued\n- next\n| a |\n|---|\n# Heading\n- under a heading\n"
    assert inline_lists(text) == [2]


@pytest.mark.parametrize("page", sorted([*(ROOT / "docs").glob("*.md"), ROOT / "README.md", ROOT / "CHANGELOG.md"]),
                         ids=lambda p: p.name)
def test_no_list_renders_inline(page):
    lines = inline_lists(page.read_text())
    assert not lines, f"{page.relative_to(ROOT)}: a list right under text (add a blank line) at lines {lines}"
