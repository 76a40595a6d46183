"""What ``etcs-hil test`` runs: scenario files, folders of them, or a suite YAML with per-test settings.

A suite file::

    name: conformance
    description: what any firmware on the contract must pass
    tests:
      - scenario: ../scenarios/case1.yaml           # relative to the suite file
      - {scenario: ../scenarios/faults/tps_disagreement.yaml, name: faults/tps, duration_s: 0.8}
      - {scenario: ../scenarios/realistic/case2.yaml, clock: lockstep}

A folder stands for every scenario file under it (sorted); a test is named by its path
relative to the folder (or the file's stem), as JUnit and the HTML report show it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from etcs_common.config import build, param, read_yaml
from etcs_common.errors import ConfigError
from etcs_common.text import shorten_path

#: A suite's tests, at most (each starts a firmware process).
MAX_TESTS = 1000
_NAME = r"[A-Za-z0-9][A-Za-z0-9_.\-/]{0,120}"


@dataclass(frozen=True)
class SuiteTest:
    scenario: str = param(doc="a scenario file, relative to the suite file")
    name: str | None = param(None, pattern=_NAME, pattern_doc="letters, digits, _ . - /")
    duration_s: float | None = param(None, gt=0, le=1e5, unit="s", doc="overrides the scenario's")
    clock: Literal["lockstep", "realtime"] | None = param(None, doc="overrides --clock for this test")


@dataclass(frozen=True)
class SuiteFile:
    name: str = param(pattern=r"[A-Za-z0-9][A-Za-z0-9_.\-]{0,62}", pattern_doc="it names the report")
    description: str = param("")
    tests: tuple[SuiteTest, ...] = param(())


@dataclass(frozen=True)
class PlannedTest:
    """One test to run: its name, the scenario file, and its settings."""

    name: str
    scenario: Path
    duration_s: float | None = None
    clock: str | None = None


def plan(paths: list[Path]) -> tuple[str, list[PlannedTest]]:
    """The suite's name and its tests, from the SUITE arguments; one ConfigError for every problem."""
    tests: list[PlannedTest] = []
    names: list[str] = []
    problems: list[str] = []
    for path in paths:
        shown = shorten_path(path)
        if path.is_dir():
            files = sorted(p for p in path.rglob("*") if p.suffix in (".yaml", ".yml") and p.is_file())
            if not files:
                problems.append(f"{shown}: a folder with no scenario file (*.yaml) in it")
            names.append(path.name)
            tests += [PlannedTest(str(f.relative_to(path).with_suffix("")), f) for f in files]
            continue
        if not path.exists():
            problems.append(f"{shown}: no such file or folder")
            continue
        data = read_yaml(path, kind="suite or scenario", known=("tests", "name", "phases", "base", "faults"))
        if "tests" in data:
            suite = build(SuiteFile, data, source=str(path))
            names.append(suite.name)
            for item in suite.tests:
                scenario = (path.parent / item.scenario).resolve()
                name = item.name or Path(item.scenario).with_suffix("").name
                tests.append(PlannedTest(name, scenario, item.duration_s, item.clock))
        else:
            names.append(path.stem)
            tests.append(PlannedTest(path.stem, path))
    seen: dict[str, int] = {}
    unique = []
    for test in tests:  # two tests of one name get -2, -3: each has a folder of its own
        seen[test.name] = seen.get(test.name, 0) + 1
        renamed = f"{test.name}-{seen[test.name]}"
        same = seen[test.name] == 1
        unique.append(test if same else PlannedTest(renamed, test.scenario, test.duration_s, test.clock))
    if not unique and not problems:
        problems.append("no test to run: give scenario files, folders of them, or a suite file")
    if len(unique) > MAX_TESTS:
        problems.append(f"expected at most {MAX_TESTS} tests, but the suite holds {len(unique)}")
    if problems:
        raise ConfigError(problems)
    return ("+".join(names) if len(names) <= 3 else f"{names[0]}+{len(names) - 1} more"), unique


def folder_name(test_name: str) -> str:
    """A test's output folder: its name with / as -."""
    return test_name.replace("/", "-")
