"""A firmware test suite as JUnit XML: a testsuite per scenario, a testcase per check and expectation."""

from __future__ import annotations

from pathlib import Path
from typing import Any
from xml.etree import ElementTree

from etcs_common.files import open_replacing


def write_suite_junit(path: Path, summary: dict[str, Any]) -> None:
    """A failed gating check is a ``failure``; a test the ECU spoiled (it crashed, never got ready) an ``error``.

    A failed check that does not gate passes, with its message in ``system-out``, as the exit code says.
    """
    tests = summary["tests"]
    root = ElementTree.Element("testsuites", name=f"etcs-hil.{summary['suite']}")
    totals = {"tests": 0, "failures": 0, "errors": 0}
    for test in tests:
        checks = test.get("checks") or []
        failures = sum(1 for c in checks if c["gating"] and not c["passed"])
        errors = 1 if test["verdict"] == "error" else 0
        suite = ElementTree.SubElement(root, "testsuite", name=test["name"], tests=str(max(len(checks), errors)),
                                       failures=str(failures), errors=str(errors), skipped="0",
                                       time=f"{test.get('wall_s', 0.0):.3f}")  # fmt: skip
        totals["tests"] += max(len(checks), errors)
        totals["failures"] += failures
        totals["errors"] += errors
        if errors:
            case = ElementTree.SubElement(suite, "testcase", classname=f"etcs-hil.{test['name']}", name="ecu", time="0")
            ElementTree.SubElement(case, "error", message=test.get("error") or "", type="ecu").text = test.get("error")
        for check in checks:
            case = ElementTree.SubElement(suite, "testcase", classname=f"etcs-hil.{test['name']}",
                                          name=check["name"], time="0")  # fmt: skip
            if check["gating"] and not check["passed"]:
                failure = ElementTree.SubElement(case, "failure", message=check["message"], type=check["kind"])
                failure.text = check["message"]
            else:
                ElementTree.SubElement(case, "system-out").text = check["message"]
    for key, value in totals.items():
        root.set(key, str(value))
    ElementTree.indent(root)
    with open_replacing(path, "wb") as file:
        ElementTree.ElementTree(root).write(file, encoding="utf-8", xml_declaration=True)
