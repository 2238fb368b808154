"""The documents' relative links: every file they name exists and every #anchor is on its page;
and every section the code, presets and ablation files name by its title is on its page.

The README and docs/ link into each other by section (results.md into results-history.md and
back); a section renamed or moved breaks such a link silently, so each one is checked here.
Anchors follow GitHub's rule for headings (lower case, punctuation dropped, spaces to hyphens)
and also count explicit `<a id="...">` tags. Comments and docstrings name a section as
`docs/results.md, "Thin columns"` (a title's first words): a section's title is its heading or
the bold text that opens its paragraph.
"""

from __future__ import annotations

import re
from functools import cache
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
LINK = re.compile(r"\]\(([^)\s]+)\)")
# docs/results.md, "A title" (or several: "A", "B" and "C"), across line breaks and "# "
TITLED = re.compile(r'docs/([\w.-]+\.md),((?:\s*(?:and\s+)?"[^"]+",?)+)')
NAMING = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md")),
          *sorted((ROOT / "docs" / "ablations").glob("*.toml")),
          *sorted((ROOT / "common" / "presets").glob("*.toml")),
          *sorted(p for d in ("actors", "learner", "evaluator", "common", "deploy", "bench")
                  for p in (ROOT / d).rglob("*.py"))]
FENCE = re.compile(r"^```.*?^```", re.S | re.M)
HEADING = re.compile(r"^#{1,6} (.+)$", re.M)


@cache
def anchors(page: Path) -> set[str]:
    """The anchors a page offers: its headings' GitHub slugs and its `<a id>` tags."""
    text = FENCE.sub("", page.read_text())
    found = set(re.findall(r'<a id="([^"]+)"', text))
    for heading in HEADING.findall(text):
        slug = re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")
        found.add(slug)
    return found


def _words(text: str) -> str:
    return re.sub(r"\s+", " ", text).strip()


@cache
def titles(page: Path) -> tuple[str, ...]:
    """A page's section titles: its headings and the bold text opening a paragraph."""
    text = FENCE.sub("", page.read_text())
    found = HEADING.findall(text)
    found += re.findall(r'^(?:<a id="[^"]+"></a>)?\*\*(.+?)\*\*', text, re.M | re.S)
    return tuple(_words(t) for t in found)


def named_sections(path: Path) -> list[tuple[str, str]]:
    """(page, title) for each section a file names as `docs/page.md, "title"`."""
    text = re.sub(r"\n\s*(?:#\s?)?", " ", path.read_text())  # comments' lines joined
    return [(m.group(1), _words(title)) for m in TITLED.finditer(text)
            for title in re.findall(r'"([^"]+)"', m.group(2))]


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


def test_titles_are_found_across_lines_and_comments(tmp_path: Path) -> None:
    page = tmp_path / "docs" / "page.md"
    page.parent.mkdir()
    page.write_text('## Over five seeds, both splits\n<a id="t"></a>**Thin columns: the\n'
                    "`wide-min` camera** (2026-12-19)\n")
    assert titles(page) == ("Over five seeds, both splits", "Thin columns: the `wide-min` camera")
    named = tmp_path / "a.toml"
    named.write_text('# the camera (docs/page.md, "Thin columns", "Over five\n'
                     '# seeds" and "Gone")\n')
    assert named_sections(named) == [("page.md", "Thin columns"), ("page.md", "Over five seeds"),
                                     ("page.md", "Gone")]


def test_every_section_named_by_title_is_on_its_page() -> None:
    missing = []
    for path in NAMING:
        for file, title in named_sections(path):
            page = ROOT / "docs" / file
            if not page.exists() or not any(t.startswith(title) for t in titles(page)):
                missing.append(f"{path.relative_to(ROOT)}: docs/{file}, {title!r}")
    assert not missing, missing
