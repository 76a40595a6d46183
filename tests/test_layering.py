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

ROOT = Path(__file__).resolve().parents[1]
PURE = (
    "emulator/plant.py", "emulator/period.py", "emulator/sensors.py", "emulator/compiled.py",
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
    planted = {"dbc/messages.py": "import hil.cli", "emulator/plant.py": "import hil.outputs",
               "controller/laws.py": "import emulator", "etcs_common/config.py": "import dbc",
               "emulator/node.py": "import controller"}  # fmt: skip
    for folder in ("etcs_common", "dbc", "emulator", "controller"):
        target = tmp_path / folder
        target.mkdir()
        for source in (ROOT / folder).glob("*.py"):
            (target / source.name).write_text(source.read_text())
        (target / "ruff.toml").write_text((ROOT / folder / "ruff.toml").read_text())
    (tmp_path / "pyproject.toml").write_text((ROOT / "pyproject.toml").read_text())
    for relative, line in planted.items():
        path = tmp_path / relative
        path.write_text(path.read_text() + f"\n{line}  # noqa: F401, E402\n")
    done = subprocess.run([sys.executable, "-m", "ruff", "check", "--select", "TID251", "--no-cache", "."],
                          cwd=tmp_path, capture_output=True, text=True, check=False, timeout=120)  # fmt: skip
    found = {line.split("-->")[1].strip().split(":")[0] for line in done.stdout.splitlines() if "-->" in line}
    assert found == set(planted), done.stdout
