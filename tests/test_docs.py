"""The README as a front door and the docs site behind it: short, its two commands first, no dead link.

No network and no MkDocs needed: links and anchors are checked against the files and their
headings (slugs as GitHub and MkDocs make them for plain headings), and the site's own
build (``mkdocs build --strict``) runs in CI.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from tests.conftest import ROOT

README = ROOT / "README.md"
DOCS = ROOT / "docs"
INSTALL = "python3 -m venv .venv && . .venv/bin/activate && pip install -e . && etcs-hil run scenarios/case1.yaml"
TESTS = ". .venv/bin/activate && pip install -e '.[test]' && python -m pytest"

LINK = re.compile(r"(?<!!)\[[^\]]*\]\(([^)\s]+)\)")
FENCE = re.compile(r"^(```|~~~).*?^\1", re.MULTILINE | re.DOTALL)


def markdown_files() -> list[Path]:
    return [README, *sorted(p for p in DOCS.rglob("*.md") if "hooks" not in p.parts)]


def slug(heading: str) -> str:
    """A heading's anchor: lower case, punctuation dropped, spaces and hyphens to one hyphen (MkDocs' toc)."""
    text = re.sub(r"\{#([\w-]+)\}\s*$", "", heading)
    text = re.sub(r"[^\w\s-]", "", text.replace("`", "")).strip().lower()
    return re.sub(r"[-\s]+", "-", text)


def anchors(path: Path) -> set[str]:
    text = FENCE.sub("", path.read_text(encoding="utf-8"))
    found = set()
    for line in text.splitlines():
        if match := re.match(r"#{1,6}\s+(.*)", line):
            explicit = re.search(r"\{#([\w-]+)\}\s*$", match.group(1))
            found.add(explicit.group(1) if explicit else slug(match.group(1)))
    return found


def test_readme_is_a_front_door() -> None:
    lines = README.read_text(encoding="utf-8").splitlines()
    assert len(lines) <= 200, f"README.md has {len(lines)} lines; the manual goes in docs/"
    assert lines[0].startswith("# etcs-hil")
    assert lines[2].startswith("On a fresh machine")
    assert lines[4:7] == ["```bash", INSTALL, "```"]
    assert lines[8:11] == ["```bash", TESTS, "```"]


def test_readme_points_at_the_docs() -> None:
    text = README.read_text(encoding="utf-8")
    assert "pip install -e '.[docs]' && mkdocs serve" in text
    assert "](docs/" in text
    assert not re.search(r"\]\(https?://", text), "the README links only into the repository"


@pytest.mark.parametrize("path", markdown_files(), ids=lambda p: p.relative_to(ROOT).as_posix())
def test_every_relative_link_resolves(path: Path) -> None:
    text = FENCE.sub("", path.read_text(encoding="utf-8"))
    text = re.sub(r"`[^`\n]*`", "", text)  # code spans are no links
    broken = []
    for target in LINK.findall(text):
        if re.match(r"[a-z]+:", target):
            continue
        file_part, _, anchor = target.partition("#")
        destination = (path.parent / file_part).resolve() if file_part else path
        if not destination.exists():
            broken.append(f"{target}: no such file")
        elif anchor and destination.suffix == ".md" and anchor not in anchors(destination):
            broken.append(f"{target}: no such heading")
    assert not broken, f"{path.relative_to(ROOT)}: " + "; ".join(broken)


def test_mkdocs_config_fetches_nothing() -> None:
    config = (ROOT / "mkdocs.yml").read_text(encoding="utf-8")
    assert re.search(r"^\s*font:\s*false", config, re.MULTILINE), "theme.font: false, or the build fetches fonts"
    assert "strict: true" in config
    for line in config.splitlines():
        assert "http://" not in line and "https://" not in line, line


def test_every_docs_page_is_in_the_nav() -> None:
    config = (ROOT / "mkdocs.yml").read_text(encoding="utf-8")
    pages = {p.relative_to(DOCS).as_posix() for p in DOCS.rglob("*.md") if "hooks" not in p.parts}
    missing = sorted(page for page in pages if page not in config)
    assert not missing, f"pages not in mkdocs.yml's nav: {missing}"


def test_generated_parts_have_their_sources() -> None:
    """Every results file a page renders exists (the benchmarks write them), and every test module has a docstring."""
    for page in DOCS.rglob("*.md"):
        for kind, name in re.findall(r"<!-- (benchmark|table3): ([\w.-]+) -->", page.read_text(encoding="utf-8")):
            results = DOCS / "benchmarks" / f"{name if kind == 'benchmark' else 'table3'}.json"
            assert results.is_file(), f"{page.relative_to(ROOT)} renders {results.relative_to(ROOT)}: run the benchmark"
    import ast

    bare = [
        p.relative_to(ROOT).as_posix()
        for p in sorted((ROOT / "tests").rglob("test_*.py"))
        if not ast.get_docstring(ast.parse(p.read_text(encoding="utf-8")))
    ]
    assert not bare, f"test modules without a docstring (the inventory lists its first paragraph): {bare}"
