"""The VM conformance driver's one retry (tests/vm/conformance_vm.py), on the host: no VM, its runs faked.

A reference or C run whose checks failed is run once more and its first try kept and named; a
run that passed, or one that could not start (exit 2), or the seeded bug's, is not.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent / "vm"))
import conformance_vm


def _fake_runs(monkeypatch: pytest.MonkeyPatch, exits: list[int]) -> list[str]:
    """Each faked run exits with the next of ``exits``, writing its folder (a summary: failed iff exit 1) and log."""
    calls: list[str] = []

    def fake(name: str, argv: list[str], out: Path, record: dict[str, Any], *, warm_up: bool, clock: str) -> None:
        rc = exits[len(calls)]
        calls.append(name)
        (out / name).mkdir()
        checks = [{"name": "expect.answers_in_time", "passed": rc == 0}, {"name": "completed", "passed": True}]
        tests = [{"name": "nominal/realistic-case3", "verdict": "pass" if rc == 0 else "fail", "checks": checks}]
        (out / name / "summary.json").write_text(json.dumps({"tests": tests}))
        (out / f"{name}.log").write_text(f"run {len(calls)}\n")
        record[name] = {"rc": rc, "folder": str(out / name), "log": str(out / f"{name}.log")}

    monkeypatch.setattr(conformance_vm, "_run_test", fake)
    return calls


def test_a_failed_run_is_run_once_more_and_its_first_try_kept(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    calls, record = _fake_runs(monkeypatch, [1, 0]), {}
    conformance_vm.run_test("reference", [], tmp_path, record, again_if_failed=True)
    assert calls == ["reference", "reference"] and record["reference"]["rc"] == 0
    first = record["reference"]["first_try"]
    assert first["rc"] == 1 and first["failed"] == {"nominal/realistic-case3": ["expect.answers_in_time"]}
    assert (tmp_path / "reference-first-try" / "summary.json").is_file()
    assert (tmp_path / "reference-first-try.log").read_text() == "run 1\n"
    assert (tmp_path / "reference.log").read_text() == "run 2\n"


def test_failing_twice_stays_failed(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    calls, record = _fake_runs(monkeypatch, [1, 1]), {}
    conformance_vm.run_test("c", [], tmp_path, record, again_if_failed=True)
    assert len(calls) == 2 and record["c"]["rc"] == 1 and record["c"]["first_try"]["rc"] == 1


@pytest.mark.parametrize(("exits", "again"), [([0], True), ([2], True), ([1], False)])
def test_no_second_run_otherwise(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, exits: list[int], again: bool
) -> None:
    calls, record = _fake_runs(monkeypatch, exits), {}
    conformance_vm.run_test("late", [], tmp_path, record, again_if_failed=again)
    assert calls == ["late"] and "first_try" not in record["late"] and record["late"]["rc"] == exits[0]
