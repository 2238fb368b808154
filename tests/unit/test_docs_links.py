"""The documents' relative links: every file they name exists and every #anchor is on its page.

The README and docs/ link into each other by section (results.md into results-history.md and
back); a section renamed or moved breaks such a link silently, so each one is checked here.
Anchors follow GitHub's rule for headings (lower case, punctuation dropped, spaces to hyphens)
and also count explicit `<a id="...">` tags.
"""

from __future__ import annotations

import re
from functools import cache
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
LINK = re.compile(r"\]\(([^)\s]+)\)")
FENCE = re.compile(r"^```.*?^```", re.S | re.M)


@cache
def anchors(page: Path) -> set[str]:
    """The anchors a page offers: its headings' GitHub slugs and its `<a id>` tags."""
    text = FENCE.sub("", page.read_text())
    found = set(re.findall(r'<a id="([^"]+)"', text))
    for heading in re.findall(r"^#{1,6} (.+)$", text, re.M):
        slug = re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")
        found.add(slug)
    return found


def links(page: Path) -> list[tuple[str, str]]:
    """(file, anchor) for each relative link of a page, code blocks left out."""
    out = []
    for target in LINK.findall(FENCE.sub("", page.read_text())):
        if re.match(r"[a-z]+:", target):  # http:, https:, mailto:
            continue
        file, _, anchor = target.partition("#")
        out.append((file, anchor))
    return out


def test_the_slug_rule_matches_githubs(tmp_path: Path) -> None:
    page = tmp_path / "page.md"
    page.write_text(
        "## Single runs, the paper's curves\n### Test flights at 100–500 training flights\n"
        '<a id="thin-columns"></a>**Thin**\n```bash\n# not a heading\n```\n'
    )
    assert anchors(page) == {
        "single-runs-the-papers-curves",
        "test-flights-at-100500-training-flights",
        "thin-columns",
    }


@pytest.mark.parametrize("page", DOCS, ids=lambda p: p.name)
def test_every_relative_link_resolves(page: Path) -> None:
    broken = []
    for file, anchor in links(page):
        target = (page.parent / file).resolve() if file else page
        if not target.exists():
            broken.append(f"{file}: no such file")
        elif anchor and target.suffix == ".md" and anchor not in anchors(target):
            broken.append(f"{file}#{anchor}: no such section")
    assert not broken, broken
