"""MkDocs hook: the parts of the docs that are generated, never pasted by hand.

A page asks for them with an HTML comment on a line of its own:

* ``<!-- benchmark: NAME -->``: the results file ``docs/benchmarks/NAME.json`` that
  ``python benchmarks/NAME.py`` writes (``benchmarks/results.py``), as a line saying when,
  where and with what it was measured, then one table per kind of record;
* ``<!-- table3: paper -->`` / ``<!-- table3: realistic -->``: the metrics tables of
  ``docs/benchmarks/table3.json`` (``python benchmarks/table3.py``);
* ``<!-- test-inventory -->``: every ``tests/**/test_*.py`` by folder, each with the first
  paragraph of its module docstring.

A results file that is missing or unreadable is a warning, so ``mkdocs build --strict`` fails.
"""

from __future__ import annotations

import ast
import json
import logging
import re
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]
RESULTS = ROOT / "docs" / "benchmarks"
TESTS = ROOT / "tests"
MARKER = re.compile(r"^<!-- (benchmark|table3): ([\w.-]+) -->$|^<!-- (test-inventory) -->$", re.MULTILINE)

log = logging.getLogger("mkdocs.hooks.generated")
WIDE = 12  # columns beyond which a table of at most 3 records is drawn turned


def on_page_markdown(markdown: str, page: Any, config: Any, files: Any) -> str:
    def replace(match: re.Match[str]) -> str:
        kind, name, inventory = match.groups()
        if inventory:
            return test_inventory()
        document = load_results(name if kind == "benchmark" else "table3", page.file.src_uri)
        if document is None:
            return f'!!! warning "No results file"\n    `docs/benchmarks/{name}.json` is missing: run the benchmark.\n'
        if kind == "benchmark":
            return render_benchmark(document)
        return render_table3(document, name)

    return MARKER.sub(replace, markdown)


def load_results(name: str, where: str) -> dict[str, Any] | None:
    path = RESULTS / f"{name}.json"
    try:
        document: dict[str, Any] = json.loads(path.read_text())
    except (OSError, ValueError) as error:
        log.warning("%s: results file %s cannot be read (%s)", where, path.relative_to(ROOT), error)
        return None
    return document


def cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, (dict, list)):
        value = json.dumps(value, separators=(", ", ": "))
    return str(value).replace("|", "\\|").replace("\n", " ")


def provenance(document: dict[str, Any]) -> str:
    machine = document.get("machine", {})
    return (
        f"Measured {str(document.get('date', '?')).replace('T', ' ')} on {machine.get('cpu', '?')} "
        f"({machine.get('cores', '?')} cores), etcs-hil {document.get('project_version', '?')}, "
        f"Python {document.get('python', '?')}: `{document.get('command', '?')}` "
        f"(`docs/benchmarks/{document.get('benchmark', '?')}.json`)."
    )


def render_benchmark(document: dict[str, Any]) -> str:
    """One table per kind of record (the same keys); a ``name`` column where a table holds several names."""
    groups: dict[tuple[str, ...], list[dict[str, Any]]] = {}
    for record in document.get("records", []):
        groups.setdefault(tuple(key for key in record if key != "name"), []).append(record)
    parts = [provenance(document), ""]
    for keys, records in groups.items():
        names = list(dict.fromkeys(str(record.get("name", "")) for record in records))
        columns = ["name", *keys] if len(names) > 1 else list(keys)
        if len(names) == 1:
            parts += [f"**{names[0]}**", ""]
        if len(columns) > WIDE and len(records) <= 3:  # a wide table of few rows reads better turned
            heads = [cell(record.get(columns[0])) for record in records]
            parts += ["| " + " | ".join([columns[0], *heads]) + " |", "|" + "---|" * (len(records) + 1)]
            parts += ["| " + " | ".join([key, *(cell(r.get(key)) for r in records)]) + " |" for key in columns[1:]]
        else:
            parts += ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
            parts += ["| " + " | ".join(cell(record.get(key)) for key in columns) + " |" for record in records]
        parts.append("")
    return "\n".join(parts)


def render_table3(document: dict[str, Any], table: str) -> str:
    columns = str(document.get("options", {}).get("columns", "")).split(" | ")
    rows = [record["cells"] for record in document.get("records", []) if record.get("table") == table]
    lines = [provenance(document), "", "| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(cell(value) for value in row) + " |" for row in rows]
    return "\n".join([*lines, ""])


def first_paragraph(path: Path) -> str:
    try:
        docstring = ast.get_docstring(ast.parse(path.read_text(encoding="utf-8")))
    except (OSError, SyntaxError, ValueError):
        docstring = None
    if not docstring:
        return "*(no module docstring)*"
    return " ".join(docstring.strip().split("\n\n")[0].split())


def test_inventory() -> str:
    """Every test module under tests/, grouped by folder, with its docstring's first paragraph."""
    by_folder: dict[str, list[Path]] = {}
    for path in sorted(TESTS.rglob("test_*.py")):
        if "__pycache__" in path.parts:
            continue
        by_folder.setdefault(path.parent.relative_to(ROOT).as_posix(), []).append(path)
    parts: list[str] = []
    for folder in sorted(by_folder, key=lambda name: (name.count("/"), name)):
        parts += [f"### `{folder}/`", ""]
        parts += [f"- **`{path.name}`**: {first_paragraph(path)}" for path in by_folder[folder]]
        parts.append("")
    count = sum(len(paths) for paths in by_folder.values())
    return f"{count} test modules in {len(by_folder)} folders.\n\n" + "\n".join(parts)
