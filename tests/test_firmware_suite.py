"""The rig judges the firmware: answer records, conformance checks, expectations, ``etcs-hil test``.

The firmware of ``examples/firmware-py`` is written from the DBC alone; its ``--bug`` flags
seed the mistakes a firmware team makes, and each must be caught by a check of the rig
(``test_each_seeded_bug_is_caught``), while the same firmware without a bug passes.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
from dataclasses import replace
from pathlib import Path
from xml.etree import ElementTree

import can
import numpy as np
import pytest

from dbc.contract import COMMAND, STATUS, load_contract
from emulator.answers import ANSWER_COLUMNS, EcuAnswers
from emulator.clocks import LockStepClock
from emulator.node import EmulatorNode
from emulator.scenario import load_scenario
from emulator.trace import COLUMNS, Trace
from etcs_common.config import ConfigError
from hil.results.conformance import conformance_checks
from hil.results.expectations import expectation_checks
from tests.conftest import ROOT, SCENARIOS

FIRMWARE = ROOT / "examples/firmware-py/etb_firmware.py"
BIN = Path(sys.executable).parent


def answers(**columns: list[float]) -> EcuAnswers:
    n = len(next(iter(columns.values())))
    data = np.zeros((n, len(ANSWER_COLUMNS)))
    data[:, ANSWER_COLUMNS.index("t")] = np.arange(n) * 1e-3
    data[:, ANSWER_COLUMNS.index("status_fresh")] = 1
    data[:, ANSWER_COLUMNS.index("answers")] = 1
    data[:, ANSWER_COLUMNS.index("latency_s")] = np.nan
    for name, values in columns.items():
        data[:, ANSWER_COLUMNS.index(name)] = values
    return EcuAnswers(data)


def failing(checks: list) -> dict[str, str]:
    return {c.name: c.message for c in checks if not c.passed}


# ---- conformance checks, on answer records made by hand --------------------------------------


def test_a_clean_record_passes_every_conformance_check() -> None:
    assert failing(conformance_checks(answers(enable=[1, 1, 1], request_v=[1.0, 2.0, 0.0]), {}, clock="lockstep")) == {}


@pytest.mark.parametrize(
    ("columns", "receive", "check"),
    [
        ({"answers": [1, 0, 1]}, {}, "unanswered_statuses"),
        ({"answers": [1, 2, 1]}, {}, "extra_commands"),
        ({"status_fresh": [1, 0, 1]}, {}, "commands_without_status"),
        ({"early": [0, 1, 0]}, {}, "commands_without_status"),
        ({"enable_off_request": [0, 0, 1]}, {}, "enable_off_request"),
        ({"answers": [1, 1, 1]}, {"rejected": {"ETC_Command:crc": 2}}, "rejected_frames"),
        ({"answers": [1, 1, 1]}, {"foreign_own_frames": {"ETC_Target": 1}}, "ecu_role"),
    ],
)
def test_each_conformance_check_fails_on_its_own_breach(columns: dict, receive: dict, check: str) -> None:
    broken = failing(conformance_checks(answers(**columns), receive, clock="realtime"))
    assert list(broken) == [check]
    assert "t = " in broken[check] or check in ("rejected_frames", "ecu_role")


def test_real_time_excuses_what_the_rig_spoiled_and_allows_a_share_as_scheduling_noise() -> None:
    late_rig = answers(answers=[1, 0, 2, 1] * 50, rig_fault=[0, 1, 0, 0] * 50)  # the rig late: the ECU is excused
    assert failing(conformance_checks(late_rig, {}, clock="realtime")) == {}
    own_fault = answers(answers=[1, 0, 2, 1] * 50)  # the same answers with the rig on time: the ECU's own doing
    assert set(failing(conformance_checks(own_fault, {}, clock="realtime"))) == {"unanswered_statuses",
                                                                               "extra_commands"}
    one_late = answers(answers=[1] * 99 + [0] + [1] * 100)  # 1 of 200: within 1 % as noise, not with 0
    assert failing(conformance_checks(one_late, {}, clock="realtime", late_share=0.01)) == {}
    assert list(failing(conformance_checks(one_late, {}, clock="realtime"))) == ["unanswered_statuses"]
    always_late = answers(answers=[0, 2] * 100)  # a firmware late every time fails whatever the share
    assert "unanswered_statuses" in failing(conformance_checks(always_late, {}, clock="realtime", late_share=0.01))
    behind = answers(answers=[0, 1] * 100, rig_fault=[0, 0, 0, 1] * 50)  # the rig itself fell behind: said, no gate
    checks = {c.name: c for c in conformance_checks(behind, {}, clock="realtime", late_share=0.01)}
    assert not checks["unanswered_statuses"].passed and not checks["unanswered_statuses"].gating
    assert "the rig itself fell behind" in checks["unanswered_statuses"].message


def test_a_testers_rejected_frame_is_not_held_against_the_ecu() -> None:
    checks = conformance_checks(answers(answers=[1, 1]), {"rejected": {"ETC_RigFaultCommand:crc": 3}}, clock="lockstep")
    rejected = next(c for c in checks if c.name == "rejected_frames")
    assert rejected.passed and "not the ECU's: 3" in rejected.message


# ---- the lock-step stall: a rejected command answers its status --------------------------------


def test_rejected_commands_advance_the_lock_step_clock_without_its_wall_timeout() -> None:
    """Every answer has a wrong CRC: each still answers its status (no wall timeout); the ETB's timeout applies."""
    contract = load_contract()
    scenario = replace(load_scenario(SCENARIOS / "case1.yaml"), duration_s=0.1)
    channel = f"stall-{os.getpid()}"
    with can.Bus(interface="virtual", channel=channel) as rig, can.Bus(interface="virtual", channel=channel) as ecu:
        node = EmulatorNode(scenario, contract, rig.send, plant_timestamps=True)
        encoder = contract.encoder(COMMAND)
        status_id = contract.message(STATUS).frame_id
        done = threading.Event()

        def bad_ecu() -> None:
            while not done.is_set():
                msg = ecu.recv(0.05)
                if msg is not None and msg.arbitration_id == status_id:
                    frame = encoder.encode({"Enable": 1, "VoltageRequest": 3.0})
                    frame.data[0] ^= 0x5A  # a wrong CRC
                    ecu.send(frame)

        thread = threading.Thread(target=bad_ecu, daemon=True)
        thread.start()
        try:
            stats = LockStepClock(scenario.control_period_s, wall_timeout_s=5.0).run(node, rig.recv)
        finally:
            done.set()
            thread.join()
    record = node.answers.record()
    assert stats.command_waits_timed_out == 0 and stats.periods == scenario.ticks
    assert (record["answers"] == 1).all() and (record["rejected"] == 1).all()
    assert node.recorder.trace()["command_timeout"][-1] == 1  # the ETB's command timeout took over
    assert "unanswered_statuses" not in failing(conformance_checks(record, node.receiver.stats.as_dict(),
                                                                   clock="lockstep"))  # fmt: skip
    assert "rejected_frames" in failing(conformance_checks(record, node.receiver.stats.as_dict(), clock="lockstep"))


# ---- expectations: syntax ------------------------------------------------------------------------


def _scenario_with(tmp_path: Path, expect: str) -> Path:
    path = tmp_path / "s.yaml"
    path.write_text(f"base: {SCENARIOS / 'faults/tps_disagreement.yaml'}\nexpect:\n{expect}")
    return path


@pytest.mark.parametrize(
    ("expect", "says"),
    [
        ("  - {name: a, signal: ETC_Command.Enabel, equals: 0}", "did you mean 'ETC_Command.Enable'"),
        ("  - {name: a, measure: settling_tme_s, at_most: 1}", "did you mean 'settling_time_s'"),
        ("  - {name: a, signal: angle_rad, measure: settling_time_s, at_most: 1}", "one of signal"),
        ("  - {name: a, signal: angle_rad}", "expected a rule"),
        ("  - {name: a, signal: angle_rad, equals: 0, after: {fault_start: tps_disagrement}}", "did you mean"),
        ("  - {name: a, signal: angle_rad, equals: 0, after: {fault_start: supply_sag}}", "this scenario's faults"),
        ("  - {name: a, signal: angle_rad, equals: 0, after: {step: 9}}", "expected a step of this scenario"),
        ("  - {name: a, signal: angle_rad, equals: 0, after: {step: 1, t_s: 2}}", "expected one event"),
        ("  - {name: a, signal: angle_rad, equals: 0}\n  - {name: a, signal: angle_rad, equals: 1}", "unique name"),
        ("  - {name: A-b, signal: angle_rad, equals: 0}", "lower-case"),
        ("  - {name: a, measure: max_abs_error_rad, within_s: 1, at_most: 1}", "reaction time"),
        ("  - {name: a, signal: angle_rad, equals: 0, bogus: 1}", "unknown key"),
    ],
)
def test_every_mistake_in_expect_is_one_line_naming_the_key(tmp_path: Path, expect: str, says: str) -> None:
    with pytest.raises(ConfigError) as raised:
        load_scenario(_scenario_with(tmp_path, expect))
    lines = raised.value.problems
    assert any(says in line and "expect[" in line and "s.yaml" in line for line in lines), lines
    assert all("\n" not in line and len(line) < 300 for line in lines)


# ---- expectations: judged on a run, and the same on its recorded log ------------------------


def _run(tmp_path: Path, scenario: Path, *extra: str) -> dict:
    out = tmp_path / "run"
    subprocess.run([str(BIN / "etcs-hil"), "run", str(scenario), "--out", str(out), "--no-plot", "--quiet", *extra],
                   check=False, capture_output=True, timeout=600)  # fmt: skip
    return json.loads((out / "report.json").read_text())


def test_a_fault_scenarios_expectations_pass_with_the_reference_ecu_and_fail_when_broken(tmp_path: Path) -> None:
    report = _run(tmp_path, SCENARIOS / "faults/tps_disagreement.yaml")
    expected = {k: v for k, v in report["checks"].items() if k.startswith("expect.")}
    assert len(expected) == 5 and all(v["passed"] and v["gating"] for v in expected.values())
    # The same log, judged by report with the scenario: the same expectations, the same outcome.
    out = tmp_path / "rep"
    code = subprocess.run([str(BIN / "etcs-hil"), "report", str(tmp_path / "run/bus.log"), "--scenario",
                           str(SCENARIOS / "faults/tps_disagreement.yaml"), "--out", str(out), "--no-plot", "--quiet"],
                          capture_output=True, timeout=600, check=False).returncode  # fmt: skip
    again = json.loads((out / "report.json").read_text())
    assert code == 0 and {k: v["passed"] for k, v in again["checks"].items() if k.startswith("expect.")} == {
        k: v["passed"] for k, v in expected.items()
    }
    # An expectation the run does not meet (the plate below 0.05 rad from 0.1 s) fails, with the time it failed.
    scenario = load_scenario(SCENARIOS / "faults/tps_disagreement.yaml")
    from emulator.expectations import Anchor, Expectation
    from hil.logs.trace import trace_from_log

    strict = Expectation(name="stays_low", signal="angle_rad", at_most=0.05, after=Anchor(t_s=0.1))
    trace = trace_from_log(tmp_path / "run/bus.log", load_contract()).trace
    check = expectation_checks([strict], trace, EcuAnswers.empty(), scenario)[0]
    assert not check.passed and "not held" in check.message and check.time_s == pytest.approx(0.1)
    # A bus signal with no answer record (a log with no command) is not held either: no evidence is no pass.
    enable = Expectation(name="enabled", signal="ETC_Command.Enable", equals=1)
    assert not expectation_checks([enable], trace, EcuAnswers.empty(), scenario)[0].passed
    # The command in force is judged: an answer missing in one period (a starved machine) leaves the
    # last command in force, until the ETB's command timeout; then there is none, and it does not hold.
    rows = len(trace["t"]) - 1
    healthy = 0.1 - 1e-9  # the run's first tenth, before the disagreement
    early = Expectation(name="enabled", signal="ETC_Command.Enable", equals=1, until=Anchor(t_s=healthy))
    gap = np.ones(rows)
    gap[3] = np.nan
    assert expectation_checks([early], trace, answers(enable=list(gap), t=list(trace["t"][:rows])), scenario)[0].passed
    timed_out = trace.data.copy()
    timed_out[3, COLUMNS.index("command_timeout")] = 1.0
    check = expectation_checks([early], Trace(timed_out), answers(enable=list(gap), t=list(trace["t"][:rows])),
                               scenario)[0]  # fmt: skip
    assert not check.passed and "no command in force" in check.message, check.message


# ---- etcs-hil test ---------------------------------------------------------------------------------


def _test(tmp_path: Path, *argv: str, timeout: float = 900) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(BIN / "etcs-hil"), "test", *argv, "--out", str(tmp_path / "t"), "--no-plot"],
                          capture_output=True, text=True, timeout=timeout, check=False)  # fmt: skip


def _firmware(*bugs: str) -> str:
    bugs_flags = "".join(f" --bug {b}" for b in bugs)
    return f"{sys.executable} {FIRMWARE} -i {{interface}} -c {{channel}} --bus-kwargs port={{port}}" + bugs_flags


@pytest.mark.slow
def test_the_reference_and_the_example_firmware_pass_and_the_outputs_are_complete(tmp_path: Path) -> None:
    suite = tmp_path / "s.yaml"
    suite.write_text(f"name: mini\ntests:\n  - {{scenario: {SCENARIOS / 'case1.yaml'}, duration_s: 0.3}}\n"
                     f"  - {{scenario: {SCENARIOS / 'faults/tps_disagreement.yaml'}, name: faults/tps}}\n")  # fmt: skip
    for ecu in ([], ["--ecu", _firmware()]):
        proc = _test(tmp_path, str(suite), *ecu)
        assert proc.returncode == 0, proc.stdout + proc.stderr
        summary = json.loads((tmp_path / "t/summary.json").read_text())
        assert summary["counts"] == {"passed": 2, "failed": 0, "errors": 0, "not_run": 0}
        for name in ("case1", "faults-tps"):
            assert {p.name for p in (tmp_path / "t" / name).iterdir()} >= {"trace.csv", "report.json", "bus.log",
                                                                          "ecu.log", "ecu.err.log"}  # fmt: skip
        junit = ElementTree.parse(tmp_path / "t/junit.xml").getroot()
        suites = junit.findall("testsuite")
        assert [s.get("name") for s in suites] == ["case1", "faults/tps"]
        assert any(c.get("name") == "expect.goes_safe" for c in suites[1].findall("testcase"))
        assert "faults/tps" in (tmp_path / "t/report.html").read_text()


#: Each seeded bug, a scenario that shows it, and the check that must catch it.
BUGS = [
    ("no_tps_check", "faults/tps_disagreement.yaml", "expect.goes_safe"),
    ("slow_safe", "faults/tps_disagreement.yaml", "expect.goes_safe"),
    ("no_recovery", "faults/tps_disagreement.yaml", "expect.recovers"),
    ("repeat_counter", "case1.yaml", "rejected_frames"),
    ("bad_crc", "case1.yaml", "rejected_frames"),
    ("enable_with_request", "faults/tps_disagreement.yaml", "enable_off_request"),
    ("talks_in_silence", "faults/status_silence.yaml", "commands_without_status"),
    # lock-step advances on the first; the second is drained as sent before the next status (real time: extra_commands)
    ("double_answer", "case1.yaml", "commands_without_status"),
    ("sluggish", "conformance/nominal_case1.yaml", "expect.settles"),
    ("stale_reaction", "conformance/nominal_case1.yaml", "angle_bound"),
    ("wrong_dlc", "case1.yaml", "rejected_frames"),
    ("sends_target", "case1.yaml", "ecu_role"),
]


@pytest.mark.slow
@pytest.mark.parametrize(("bug", "scenario", "check"), BUGS, ids=[b[0] for b in BUGS])
def test_each_seeded_bug_is_caught(tmp_path: Path, bug: str, scenario: str, check: str) -> None:
    proc = _test(tmp_path, str(SCENARIOS / scenario), "--ecu", _firmware(bug))
    assert proc.returncode == 1, proc.stdout + proc.stderr
    test = json.loads((tmp_path / "t/summary.json").read_text())["tests"][0]
    failed = {c["name"] for c in test["checks"] if c["gating"] and not c["passed"]}
    assert test["verdict"] == "fail" and check in failed, failed


@pytest.mark.slow
def test_a_misbehaving_firmware_is_a_test_error_and_the_suite_goes_on(tmp_path: Path) -> None:
    crash = tmp_path / "crash.py"
    crash.write_text("import sys\nprint('boom: no licence dongle', file=sys.stderr)\nsys.exit(3)\n")
    stubborn = tmp_path / "stubborn.py"
    stubborn.write_text("import signal, time\nsignal.signal(signal.SIGTERM, signal.SIG_IGN)\nprint('READY', "
                        "flush=True)\ntime.sleep(600)  # stubborn-marker\n")  # fmt: skip
    case1_short = tmp_path / "short.yaml"  # 50 periods: a firmware that never answers costs 50 lock-step timeouts
    case1_short.write_text(f"base: {SCENARIOS / 'case1.yaml'}\nduration_s: 0.05\n")
    for script, says in ((crash, "code 3"), (stubborn, "")):
        proc = _test(tmp_path, str(case1_short), "--ecu", f"{sys.executable} {script}",
                     "--ecu-ready-timeout", "5", "--lockstep-timeout", "0.05", "--ecu-grace", "0.5")  # fmt: skip
        assert proc.returncode == 1, proc.stdout + proc.stderr
        test = json.loads((tmp_path / "t/summary.json").read_text())["tests"][0]
        assert test["verdict"] in ("error", "fail") and says in (test.get("error") or "")
    flood = tmp_path / "flood.py"  # a firmware that floods the bus with frames of an ID outside the contract
    flood.write_text("import sys, can\n"
                     "bus = can.Bus(interface='udp_multicast', channel=sys.argv[1], port=int(sys.argv[2]))"
                     "\nprint('READY', flush=True)\nmsg = can.Message(arbitration_id=0x7FF, data=bytes(8), "
                     "is_extended_id=False)\nwhile True:\n    bus.send(msg)  # flood-marker\n")  # fmt: skip
    proc = _test(tmp_path, str(case1_short), "--ecu", f"{sys.executable} {flood} {{channel}} {{port}}",
                 "--lockstep-timeout", "0.05", "--ecu-grace", "1")  # fmt: skip
    test = json.loads((tmp_path / "t/summary.json").read_text())["tests"][0]
    assert proc.returncode == 1 and test["verdict"] == "fail", proc.stdout + proc.stderr
    assert "unanswered_statuses" in {c["name"] for c in test["checks"] if not c["passed"]}
    markers = (b"stubborn-marker", b"flood-marker")
    survivors = [p for p in Path("/proc").iterdir() if p.name.isdigit() and any(m in _cmdline(p) for m in markers)]
    assert not survivors
    proc = _test(tmp_path, str(SCENARIOS / "case1.yaml"), "--ecu", "no-such-firmware-xyz -c {channel}")
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and "no-such-firmware-xyz" in proc.stderr


def _cmdline(proc: Path) -> bytes:
    try:
        return (proc / "cmdline").read_bytes()
    except OSError:
        return b""
