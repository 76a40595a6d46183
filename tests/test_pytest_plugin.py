"""The pytest plugin (``hil.firmware.pytest_plugin``, entry point ``etcs_hil``): HIL tests written in pytest.

Each test writes a firmware team's test file and runs pytest on it with ``pytester``: in this
process for the reference ECU (the autouse ``no_leaked_virtual_buses`` then proves the inner
runs closed their buses), in a subprocess for a firmware process.
"""

from __future__ import annotations

import json
import os
import re
import sys
import threading
from importlib.metadata import entry_points
from pathlib import Path
from xml.etree import ElementTree

import pytest

from tests.conftest import ROOT, SCENARIOS

pytest_plugins = ["pytester"]

FIRMWARE = ROOT / "examples/firmware-py/etb_firmware.py"
EXAMPLE_ECU = f"{sys.executable} {FIRMWARE} -i {{interface}} -c {{channel}} --bus-kwargs port={{port}}"


#: Hypothesis' plugin imports all of hypothesis at the end of every inner session (seconds): not needed here.
QUIET = ("-p", "no:hypothesispytest")


@pytest.fixture(scope="module", autouse=True)
def numba_loaded_before_the_inner_runs() -> None:
    """pytester's in-process runs drop, afterwards, every module first imported during them.

    numba imports parts of itself on its first compile: first done inside an inner run, they
    were imported again after it, and a later compile in this process (a sweep's batch kernel)
    met two ``numba.core.types`` classes of one name ("AssertionError: <class
    '...Dispatcher'>"). Compiled once here, numba is whole in the snapshot pytester restores.
    """
    import numba

    assert numba.njit(lambda x: 2.0 * x)(1.0) == 2.0


def rig_threads() -> list[str]:
    return [t.name for t in threading.enumerate() if t.name.startswith("etb-")]


def test_the_entry_point_names_the_plugin() -> None:
    found = {ep.name: ep.value for ep in entry_points(group="pytest11")}
    assert found.get("etcs_hil") == "hil.firmware.pytest_plugin"


def test_a_whole_run_passes_and_its_files_are_in_the_report_and_the_junit_xml(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(f"""
        from pathlib import Path

        def test_case1(etb, etb_rig):
            assert etb_rig.interface == "virtual" and etb_rig.clock == "lockstep" and etb_rig.ecu is None
            result = etb.run("{SCENARIOS}/case1.yaml", duration_s=0.3)
            result.assert_passed()
            assert result.passed and result.verdict == "pass" and not result.failed_checks()
            assert result.checks["unanswered_statuses"].passed and result.checks["completed"].gating
            assert result.report["rows"] == 301
            assert sorted(result.files) == ["bus_log", "report", "trace"]
            assert all(Path(p).is_file() for p in result.files.values())
    """)
    junit = pytester.path / "junit.xml"
    result = pytester.runpytest(*QUIET, "-rA", f"--junitxml={junit}")
    result.assert_outcomes(passed=1)
    result.stdout.fnmatch_lines(["etcs-hil: virtual, lockstep, the reference ECU in this process",
                                 "*Captured etcs-hil call*", "case1: PASS  *", "  trace.csv    */trace.csv",
                                 "  report.json  */report.json", "  bus.log      */bus.log"])  # fmt: skip
    properties = {p.get("name"): p.get("value") for p in ElementTree.parse(junit).iter("property")}
    assert properties["etb_verdict"] == "case1: pass"
    files = [Path(p) for p in properties["etb_files"].split(", ")]
    assert [p.name for p in files] == ["trace.csv", "report.json", "bus.log"] and all(p.is_file() for p in files)
    assert json.loads(files[1].read_text())["mode"] == "pytest"
    assert rig_threads() == []


def test_a_fault_switched_at_run_time_puts_the_ecu_safe_and_back_in_the_same_period_every_run(
    pytester: pytest.Pytester,
) -> None:
    pytester.makepyfile(f"""
        import pytest

        @pytest.mark.parametrize("again", [1, 2])
        def test_tps_disagreement(etb, again):
            run = etb.start("{SCENARIOS}/faults/rig_control.yaml")
            assert run.wait_until(lambda s: s.t >= 0.2).t == pytest.approx(0.2)
            run.inject("tps_disagreement", target="tps2", value=0.1)
            safe = run.wait_until(lambda s: s.ecu_enable == 0)
            assert safe.faults_active == ("tps_disagreement",) and safe.last_rig_command == "applied"
            run.clear()
            back = run.wait_until(lambda s: s.ecu_enable == 1)
            assert back.faults_active == () and back.t > safe.t
            result = run.finish()
            result.assert_passed()
            fault, = result.report["faults"]
            assert (fault["source"], fault["target"], fault["start_s"]) == ("bus", "tps2", 0.201)
            print("SAFE", safe.t, "BACK", back.t, "END", fault["end_s"])
    """)
    result = pytester.runpytest(*QUIET, "-s")
    result.assert_outcomes(passed=2)
    lines = [line for line in result.outlines if "SAFE" in line]
    assert len(lines) == 2 and lines[0].split("SAFE")[1] == lines[1].split("SAFE")[1], lines  # deterministic
    assert rig_threads() == []


def test_a_fault_injected_through_the_control_api_lands_in_the_same_period_every_run(
    pytester: pytest.Pytester,
) -> None:
    """``etb.start(..., control=True)``: the run's control API, its client as ``run.control``."""
    pytester.makepyfile(f"""
        import pytest

        @pytest.mark.parametrize("again", [1, 2])
        def test_api_disagreement(etb, again):
            run = etb.start("{SCENARIOS}/faults/rig_control.yaml", control=True)
            info = run.control.info()
            assert (info["mode"], info["control"], info["clock"]) == ("pytest", True, "lockstep")
            assert run.wait_until(lambda s: s.t >= 0.2).t == pytest.approx(0.2)
            fault = run.control.inject_fault("tps_disagreement", "tps2", angle_error_rad=0.1)
            run.control.mark("tps2 disagrees")
            safe = run.wait_until(lambda s: s.ecu_enable == 0)
            assert safe.faults_active == ("tps_disagreement",)
            assert [f["id"] for f in run.control.state()["control"]["api_faults"]] == [fault]
            run.control.clear_fault(fault)
            back = run.wait_until(lambda s: s.ecu_enable == 1)
            assert back.faults_active == () and back.t > safe.t
            result = run.finish()
            (logged,) = result.report["faults"]
            assert (logged["kind"], logged["target"]) == ("tps_disagreement", "tps2")
            assert [e["label"] for e in result.report["events"]] == ["tps2 disagrees"]
            assert [a["action"] for a in result.report["steering"]] == ["fault", "mark", "clear_fault"]
            print("API", logged["start_s"], logged["end_s"], safe.t, back.t)
    """)
    result = pytester.runpytest(*QUIET, "-s")
    result.assert_outcomes(passed=2)
    lines = [line.split("API ")[1] for line in result.outlines if "API " in line]
    assert lines == ["0.201 0.202 0.201 0.211"] * 2, lines  # the fault in the period held, on every run
    assert rig_threads() == [] and not [t for t in threading.enumerate() if t.name == "etcs-live-server"]


def test_failures_say_why_and_every_run_is_closed_however_the_test_ends(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(f"""
        import pytest

        CASE1 = "{SCENARIOS}/case1.yaml"

        def test_a_failing_check(etb):
            run = etb.start(CASE1, duration_s=0.5)
            run.wait_until(lambda s: s.t >= 0.1)
            run.inject("hbridge_disabled")
            run.finish().assert_passed()

        def test_a_predicate_that_never_holds(etb):
            etb.start(CASE1, duration_s=0.2).wait_until(lambda s: s.angle_rad > 2.5)

        def test_a_bad_fault_is_refused_before_anything_is_sent(etb):
            run = etb.start(CASE1, duration_s=0.2)
            with pytest.raises(ValueError, match="'tps_disagree'"):
                run.inject("tps_disagree", target="tps2", value=0.1)
            with pytest.raises(ValueError, match="required for a 'tps_offset' fault"):
                run.inject("tps_offset", target="tps1")
            with pytest.raises(ValueError, match="'hbridge_disabled' fault acts on the actuator and takes no target"):
                run.inject("hbridge_disabled", target="tps1")
            result = run.finish()
            assert result.report["bus"]["rig_commands"]["applied"] == 0 and result.passed

        def test_a_test_that_fails_while_its_run_goes_on(etb):
            run = etb.start(CASE1, duration_s=30)
            run.wait_until(lambda s: s.t >= 0.05)
            assert False, "deliberately, in the middle of the run"
    """)
    result = pytester.runpytest(*QUIET)
    result.assert_outcomes(passed=1, failed=3)
    said = (re.search(r"etcs-hil: case1 failed \((.+)\):$", line) for line in result.outlines)
    folder = next(m.group(1) for m in said if m)
    report = json.loads((Path(folder) / "report.json").read_text())
    failing = [c["message"] for c in report["checks"].values() if c["gating"] and not c["passed"]]
    assert failing and report["verdict"] == "fail"
    for message in failing:  # in the assertion and in the report section
        assert sum(message in line for line in result.outlines) >= 2, message
    result.stdout.fnmatch_lines([
        "E*AssertionError: etcs-hil: case1 failed*", "*Captured etcs-hil call*", "  FAILED angle_bound: *",
        "E*wait_until(lambda s: s.angle_rad > 2.5): the run ended at t = 0.2000 s before it held; last state: t = *",
        "*Captured etcs-hil teardown*", "case1: FAIL  *", "  stopped before the end of its scenario*",
        "  FAILED completed: the run stopped at t = 0.05* of 30 s*",
    ])  # fmt: skip
    assert rig_threads() == []  # and no virtual bus is left open (the autouse fixture)


def test_bad_options_are_one_line_of_error(pytester: pytest.Pytester) -> None:
    pytester.makepyfile("def test_nothing(etb):\n    pass\n")
    result = pytester.runpytest(*QUIET, "--etb-ecu", "no-such-firmware -i {interface}")
    assert result.ret == pytest.ExitCode.USAGE_ERROR
    assert [line for line in result.errlines if line.strip()] == [
        "ERROR: --etb-ecu: no program 'no-such-firmware' (not on PATH)"]  # fmt: skip
    result = pytester.runpytest(*QUIET, "--etb-ecu", "fw {nope}")
    assert result.ret == pytest.ExitCode.USAGE_ERROR
    assert any("--etb-ecu: unknown placeholder {nope}" in line for line in result.errlines)
    result = pytester.runpytest(*QUIET, "--etb-ecu", f"{sys.executable} -V", "--etb-interface", "virtual")
    assert result.ret == pytest.ExitCode.USAGE_ERROR
    assert any("--etb-interface virtual is a bus inside this process" in line for line in result.errlines)


def test_p_no_etcs_hil_turns_the_plugin_off(pytester: pytest.Pytester) -> None:
    pytester.makepyfile("def test_uses_it(etb):\n    pass\n")
    result = pytester.runpytest(*QUIET, "-p", "no:etcs_hil")
    result.assert_outcomes(errors=1)
    result.stdout.fnmatch_lines(["*fixture 'etb' not found*"])
    assert "etcs-hil:" not in result.stdout.str()


@pytest.mark.slow
def test_a_firmware_process_passes_case1_and_none_survives_its_test(pytester: pytest.Pytester) -> None:
    pids = pytester.path / "pids"
    pytester.makepyfile(f"""
        from pathlib import Path

        def test_case1(etb):
            result = etb.run("{SCENARIOS}/case1.yaml", duration_s=0.3)
            result.assert_passed()
            assert result.report["controller"] == "external" and result.report["ecu"]["ready_via"]
            assert result.files["ecu_stdout"].name == "ecu.log" and result.files["ecu_stderr"].is_file()
            with open("{pids}", "a") as out:
                out.write(f"{{result.report['ecu']['pid']}}\\n")

        def test_fails_mid_run(etb):
            run = etb.start("{SCENARIOS}/case1.yaml", duration_s=30)
            with open("{pids}", "a") as out:
                out.write(f"{{run.ecu_pid}}\\n")
            run.wait_until(lambda s: s.t >= 0.05)
            assert False, "deliberately, with the firmware running"
    """)
    result = pytester.runpytest_subprocess(*QUIET, "-rA", "--etb-ecu", EXAMPLE_ECU)
    result.assert_outcomes(passed=1, failed=1)
    result.stdout.fnmatch_lines([f"etcs-hil: udp_multicast, lockstep, --etb-ecu {EXAMPLE_ECU!r}",
                                 "  ecu.log      */ecu.log", "  ecu.err.log  */ecu.err.log"])  # fmt: skip
    numbers = [int(n) for n in pids.read_text().split()]
    assert len(numbers) == 2
    for pid in numbers:
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)
