"""``etcs-hil test`` in real time on the VM's vcan0: the reference ECU, the C example firmware, a seeded bug.

Why: the conformance suite's promise is judging a firmware that is a process of its own, on a
real bus, at its period. The host kernel has no CAN, so this boots the VM once and runs
``tests/vm/conformance_vm.py`` inside (its docstring says how and why the Python programs are
forked), which

* builds ``examples/firmware-c`` with its Makefile (``-Werror``),
* runs ``tests/vm/suites/conformance_rt25.yaml`` (``suites/conformance.yaml`` at 25 Hz, the rate
  the VM holds: ``tests/vm/README.md``) with ``-i socketcan -c vcan0 --clock realtime``, once
  with the reference ECU and once with ``--ecu "etb_client --period 0.04 {channel}"``,
* and runs the example Python firmware with ``--bug late_answer`` on one nominal scenario at
  10 Hz: it answers 1.5 periods late, which real time must catch and lock-step cannot see.

The tests read what it wrote: exit codes, ``summary.json``, each test's ``report.json``.
"""

from __future__ import annotations

import dataclasses
import json
import shlex
import sys
from pathlib import Path
from typing import Any

import provision
import pytest
import vmrun
import yaml

pytestmark = pytest.mark.vm

ROOT = Path(__file__).resolve().parents[2]
SUITE = ROOT / "tests" / "vm" / "suites" / "conformance_rt25.yaml"
#: The whole run took 220-240 s on an idle 2-core host, 9-10 min on a loaded one: generous.
TIMEOUT_S = 1800.0
PERIOD_S = 0.04


@dataclasses.dataclass(frozen=True)
class ConformanceBoot:
    """What the VM run left: the driver's record (exit codes, wall times) and each run's folder."""

    result: vmrun.VmResult
    out: Path
    record: dict[str, Any]

    def run(self, name: str) -> dict[str, Any]:
        assert name in self.record, f"{name} did not run in the VM: {self.record}\n{self.result.output[-4000:]}"
        return dict(self.record[name])

    def summary(self, name: str) -> dict[str, Any]:
        path = self.out / name / "summary.json"
        assert path.is_file(), f"{name} wrote no summary.json; its log:\n{self.log(name)}"
        return dict(json.loads(path.read_text()))

    def report(self, name: str, test: dict[str, Any]) -> dict[str, Any]:
        return dict(json.loads((self.out / name / test["folder"] / "report.json").read_text()))

    def log(self, name: str) -> str:
        path = self.out / f"{name}.log"
        return path.read_text(errors="replace") if path.is_file() else f"(no {path.name})"


@pytest.fixture(scope="module")
def conformance(vm: provision.VmAssets, tmp_path_factory: pytest.TempPathFactory) -> ConformanceBoot:
    out = tmp_path_factory.mktemp("conformance")
    command = shlex.join([sys.executable, "tests/vm/conformance_vm.py", "--out", str(out)])
    result = vmrun.run_in_vm(command, timeout_s=TIMEOUT_S, rwdir=out, cwd=ROOT, assets=vm)
    path = out / "conformance.json"
    assert result.rc == 0 and path.is_file(), f"the VM run exited {result.rc}:\n{result.output[-6000:]}"
    record = json.loads(path.read_text())
    walls = ", ".join(f"{name} {record[name]['wall_s']:.0f} s" for name in ("reference", "c", "late", "late-lockstep")
                      if name in record)  # fmt: skip
    make_s = record.get("make_s", float("nan"))
    print(f"\nVM conformance: boot {result.boot_s:.0f} s, imports {record['imports_s']:.0f} s, make {make_s:.0f} s, "
          f"{walls}; whole VM run {result.elapsed_s:.0f} s; files in {out}")  # fmt: skip
    for name in ("reference", "c"):  # a run the VM's stalls failed is run once more (conformance_vm.run_test)
        if "first_try" in record.get(name, {}):
            print(f"VM conformance: {name} failed its first try, run again: {record[name]['first_try']['failed']}")
    return ConformanceBoot(result, out, record)


def _suite_names() -> list[str]:
    return [test["name"] for test in yaml.safe_load(SUITE.read_text())["tests"]]


def _failed(test: dict[str, Any]) -> list[str]:
    return [check["name"] for check in test["checks"] if check["gating"] and not check["passed"]]


def _assert_whole_suite_passed(boot: ConformanceBoot, name: str) -> dict[str, Any]:
    run = boot.run(name)
    summary = boot.summary(name)
    bad = {t["name"]: t.get("error") or _failed(t) for t in summary["tests"] if t["verdict"] != "pass"}
    assert run["rc"] == 0 and not bad, f"{name}: exit {run['rc']}, not passed: {bad}\n{boot.log(name)}"
    assert [t["name"] for t in summary["tests"]] == _suite_names()
    assert summary["counts"] == {"passed": len(_suite_names()), "failed": 0, "errors": 0, "not_run": 0}
    for test in summary["tests"]:  # really on vcan0, in real time, at the VM suite's period
        report = boot.report(name, test)
        assert (test["clock"], test["channel"], report["interface"]) == ("realtime", "vcan0", "socketcan"), test
        assert report["clock"]["kind"] == "realtime" and report["clock"]["period_s"] == PERIOD_S, report["clock"]
        assert report["clock"]["resyncs"] <= report["clock"]["overruns"], report["clock"]
    return summary


def test_the_c_example_builds_with_its_makefile(conformance: ConformanceBoot) -> None:
    record = conformance.record
    assert record.get("generate_rc", 0) == 0, (conformance.out / "generate.log").read_text(errors="replace")
    assert record["make_rc"] == 0, (conformance.out / "make.log").read_text(errors="replace")
    assert "-Werror" in (conformance.out / "make.log").read_text()


def test_the_reference_ecu_passes_the_conformance_suite_in_real_time_on_vcan0(
    conformance: ConformanceBoot, record_property: Any
) -> None:
    summary = _assert_whole_suite_passed(conformance, "reference")
    record_property("wall_s", conformance.run("reference")["wall_s"])
    assert summary["ecu"] is not None and "etcs-controller" in summary["ecu"]


def test_the_c_firmware_passes_the_conformance_suite_in_real_time_on_vcan0(
    conformance: ConformanceBoot, record_property: Any
) -> None:
    summary = _assert_whole_suite_passed(conformance, "c")
    record_property("wall_s", conformance.run("c")["wall_s"])
    assert summary["ecu"].endswith(f"etb_client --period {PERIOD_S} {{channel}}"), summary["ecu"]
    for test in summary["tests"]:
        report = conformance.report("c", test)
        assert report["ecu"]["exit"] == "exited with code 0", report["ecu"]  # SIGTERM: exit 0
        assert report["ecu"]["ready_via"] == "READY", report["ecu"]
        log = (conformance.out / "c" / test["folder"] / "ecu.log").read_text()
        counts = dict(item.split("=") for item in log.splitlines()[-1].removeprefix("etb_client: ").split())
        assert counts["crc_errors"] == counts["length_errors"] == "0", log
        if test["name"] == "faults/status-counter-freeze":  # 0.48 s of repeated counters: 12 periods
            assert 1 <= int(counts["counter_errors"]) <= 12, log  # the firmware saw them (and went safe)
        else:
            assert counts["counter_errors"] == "0", log
        assert counts["send_errors"] == "0" and counts["statuses"] == counts["commands"], log


def test_a_firmware_answering_late_fails_in_real_time(conformance: ConformanceBoot, record_property: Any) -> None:
    """``--bug late_answer`` sleeps 1.5 periods before each answer: lock-step waits for it, real time must not."""
    run = conformance.run("late")
    record_property("wall_s", run["wall_s"])
    summary = conformance.summary("late")
    assert run["rc"] == 1 and summary["counts"]["failed"] == 1, f"exit {run['rc']}\n{conformance.log('late')}"
    (test,) = summary["tests"]
    failed = _failed(test)
    assert {"unanswered_statuses", "extra_commands"} & set(failed), failed
    assert "rejected_frames" not in failed and "ecu_role" not in failed, failed  # its frames are right, only late
    assert test["clock"] == "realtime" and test["channel"] == "vcan0"


def test_lock_step_cannot_see_a_late_answer(conformance: ConformanceBoot) -> None:
    """The same firmware and scenario in lock-step pass: the rig waits for each answer, however late."""
    run = conformance.run("late-lockstep")
    summary = conformance.summary("late-lockstep")
    failed = [_failed(test) for test in summary["tests"]]
    assert run["rc"] == 0, f"exit {run['rc']}: {failed}\n{conformance.log('late-lockstep')}"
    assert [t["clock"] for t in summary["tests"]] == ["lockstep"]
