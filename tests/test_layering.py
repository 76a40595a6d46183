"""The physics and the laws are pure functions: their modules import no bus, no clock, no file or thread.

ruff checks the arrows between the packages (``banned-api`` in each package's ``ruff.toml``:
``etcs_common`` imports none of the others, ``dbc`` no node, ``emulator`` and ``controller``
not each other and not ``hil``). ruff's bans hold for a whole configuration, so the rule
*inside* a package, that its plant, sensor and law modules stay free of I/O while its node
modules wrap them on a bus, is checked here, on every import the modules make (lazy ones too).
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import ROOT

PURE = (
    "emulator/model/plant.py", "emulator/model/period.py", "emulator/model/sensors.py", "emulator/model/compiled.py",
    "controller/laws.py", "controller/compiled.py", "controller/plausibility.py",
    "etcs_common/signals.py", "etcs_common/throttle.py",
)  # fmt: skip
#: What a pure function of state, input, parameters and time has no business with.
IMPURE = ("can", "cantools", "socket", "threading", "time", "subprocess", "yaml", "os", "signal", "hil", "dbc",
          "asyncio", "multiprocessing", "random")  # fmt: skip


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), str(path))
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


@pytest.mark.parametrize("module", PURE)
def test_the_physics_and_laws_import_no_io(module: str) -> None:
    bad = _imports(ROOT / module) & set(IMPURE)
    assert not bad, f"{module} imports {sorted(bad)}: physics and laws are pure functions (the nodes wrap them)"


def test_ruff_refuses_an_arrow_of_the_house_that_runs_upwards(tmp_path: Path) -> None:
    """The packages' bans are live: a copy of the tree with one upward import in each fails ruff, naming it."""
    planted = {"dbc/messages.py": "import hil.cli", "emulator/model/plant.py": "import hil.results.outputs",
               "controller/laws.py": "import emulator", "etcs_common/config.py": "import dbc",
               "emulator/node.py": "import controller"}  # fmt: skip
    for folder in ("etcs_common", "dbc", "emulator", "controller"):
        target = tmp_path / folder
        target.mkdir()
        for source in (ROOT / folder).rglob("*.py"):
            copy = target / source.relative_to(ROOT / folder)
            copy.parent.mkdir(parents=True, exist_ok=True)
            copy.write_text(source.read_text())
        (target / "ruff.toml").write_text((ROOT / folder / "ruff.toml").read_text())
    (tmp_path / "pyproject.toml").write_text((ROOT / "pyproject.toml").read_text())
    for relative, line in planted.items():
        path = tmp_path / relative
        path.write_text(path.read_text() + f"\n{line}  # noqa: F401, E402\n")
    done = subprocess.run([sys.executable, "-m", "ruff", "check", "--select", "TID251", "--no-cache", "."],
                          cwd=tmp_path, capture_output=True, text=True, check=False, timeout=120)  # fmt: skip
    found = {line.split("-->")[1].strip().split(":")[0] for line in done.stdout.splitlines() if "-->" in line}
    assert found == set(planted), done.stdout


# ---- the import graph of the whole house ----------------------------------------------------------

PACKAGES = ("etcs_common", "dbc", "emulator", "controller", "hil")
#: The most modules one package folder may hold: past that, a room wants splitting by job.
MAX_MODULES_PER_FOLDER = 12


def _modules() -> dict[str, Path]:
    found = {}
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            name = ".".join(path.relative_to(ROOT).with_suffix("").parts)
            found[name.removesuffix(".__init__")] = path
    return found


def _import_graph() -> tuple[dict[str, set[str]], list[tuple[str, str]]]:
    """Every first-party import (lazy ones too) as module -> modules; and private names taken across modules."""
    modules = _modules()

    def owner(name: str) -> str | None:
        while name and name not in modules:
            name = name.rpartition(".")[0]
        return name or None

    edges: dict[str, set[str]] = {name: set() for name in modules}
    private: list[tuple[str, str]] = []
    for name, path in modules.items():
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                targets = [owner(alias.name) for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                targets = []
                for alias in node.names:
                    full = f"{node.module}.{alias.name}"
                    targets.append(owner(full) if full in modules else owner(node.module))
                    if alias.name.startswith("_") and full not in modules and owner(node.module) not in (None, name):
                        private.append((name, full))
            else:
                continue
            edges[name] |= {t for t in targets if t is not None and t != name}
    return edges, private


def _circles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan's algorithm, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    circles: list[list[str]] = []
    for root, first in edges.items():
        if root in index:
            continue
        work = [(root, iter(sorted(first)))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = len(index)
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(edges[child]))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.append(member)
                    if member == node:
                        break
                if len(component) > 1:
                    circles.append(sorted(component))
    return circles


def test_the_import_graph_has_no_circle() -> None:
    edges, _ = _import_graph()
    assert _circles(edges) == [], "modules that import each other, directly or round about"


def test_the_circle_finder_finds_a_circle() -> None:
    assert _circles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _circles({"a": {"b"}, "b": set()}) == []


def test_no_module_takes_a_private_name_from_another() -> None:
    _, private = _import_graph()
    assert private == [], "a name another module needs is not private: make it public in its home"


def test_the_commands_are_the_top_floor_of_hil() -> None:
    """Nothing in hil imports a command module but the dispatcher and the commands themselves."""
    edges, _ = _import_graph()
    upward = sorted(
        (name, target)
        for name, targets in edges.items()
        for target in targets
        if target.startswith("hil.commands") and not name.startswith(("hil.commands", "hil.cli", "hil.__main__"))
    )
    assert upward == []


def test_no_package_folder_holds_more_than_twelve_modules() -> None:
    crowded = {}
    for package in PACKAGES:
        for folder in [ROOT / package, *(p for p in (ROOT / package).rglob("*") if p.is_dir())]:
            modules = [p for p in folder.glob("*.py") if p.name != "__init__.py"]
            # hil/commands holds one module per subcommand (cantools' subparsers/): its count is the CLI's.
            exempt = folder == ROOT / "hil" / "commands"
            if (folder / "__init__.py").is_file() and len(modules) > MAX_MODULES_PER_FOLDER and not exempt:
                crowded[str(folder.relative_to(ROOT))] = len(modules)
    assert crowded == {}, f"more than {MAX_MODULES_PER_FOLDER} modules in one room"
