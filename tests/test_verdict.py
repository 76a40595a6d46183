"""Verdicts: the episodes of a trace, the exit codes of runs, JUnit output, and --log formats."""

from __future__ import annotations

import json
from pathlib import Path
from xml.etree import ElementTree

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from emulator.node import PLANT_TIME_EPOCH_S
from emulator.trace import COLUMNS, Trace
from hil.cli import main as hil_main
from hil.results.verdict import Check, bound_episodes, judge, write_junit
from tests.conftest import ROOT

CASE1 = str(ROOT / "scenarios" / "case1.yaml")
PERIOD = 0.001


def _trace(theta: np.ndarray, *, low: float = 0.0, high: float = 0.5, timeout: np.ndarray | None = None) -> Trace:
    rows = len(theta)
    data = np.zeros((rows, len(COLUMNS)))
    col = {name: i for i, name in enumerate(COLUMNS)}
    data[:, col["t"]] = np.arange(rows) * PERIOD
    data[:, col["theta"]] = theta
    data[:, col["theta_ref"]] = 0.25
    data[:, col["z1"]] = theta - 0.25
    data[:, col["bound_low"]], data[:, col["bound_high"]] = low, high
    data[:, col["envelope_low"]] = data[:, col["envelope_high"]] = 0.25
    if timeout is not None:
        data[:, col["command_timeout"]] = timeout
    return Trace(data)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-0.2, 0.7, allow_nan=False), min_size=1, max_size=200))
def test_episodes_are_the_maximal_runs_outside_the_bound(angles: list[float]) -> None:
    theta = np.array(angles)
    trace = _trace(theta)
    violations, _ = bound_episodes(trace, PERIOD)
    angle = [e for e in violations if e.kind == "angle_bound"]
    outside = (theta <= 0.0) | (theta >= 0.5)
    # Every outside row is in exactly one episode, and episodes never touch (they are maximal).
    covered = np.zeros(len(theta), dtype=bool)
    for e in angle:
        first, rows = round(e.start_s / PERIOD), round(e.duration_s / PERIOD)
        assert not covered[first : first + rows].any()
        assert outside[first : first + rows].all()
        assert first == 0 or not outside[first - 1]
        assert first + rows == len(theta) or not outside[first + rows]
        depth = np.maximum(0.0 - theta, theta - 0.5)[first : first + rows].max()
        assert e.depth_rad == pytest.approx(depth)
        covered[first : first + rows] = True
    assert np.array_equal(covered, outside)
    verdict = judge(trace, PERIOD)
    z1 = theta - 0.25  # as the trace has it (the error bound can differ from the angle bound by rounding)
    error_outside = (z1 <= -0.25) | (z1 >= 0.25)
    assert verdict.passed == (not (outside | error_outside).any())
    assert verdict.as_dict()["episode_counts"]["angle_bound"] == len(angle)


def test_a_run_that_leaves_its_bounds_fails_with_the_episode(tmp_path: Path, capsys) -> None:
    scenario = tmp_path / "tight.yaml"
    scenario.write_text(
        f"base: {CASE1}\nname: tight\nduration_s: 0.3\nphases:\n"
        "  - {start_s: 0.0, kind: hold, target_rad: 0.4, envelope_rad: [0.4, 0.4], bounds_rad: [0.0, 0.4005]}\n"
    )
    for command in ("simulate", "run"):
        out = tmp_path / command
        code = hil_main([command, str(scenario), "--controller", "pid", "--out", str(out), "--no-plot"])
        assert code == 1, command
        printed = capsys.readouterr().out
        assert "FAIL" in printed and "angle bound" in printed
        report = json.loads((out / "report.json").read_text())
        trace = Trace.read_csv(out / "trace.csv")  # every output is still written
        assert report["verdict"] == "fail" and report["reasons"][0].startswith("angle bound")
        first = report["violations"][0]
        above = np.flatnonzero(trace["theta"] >= trace["bound_high"])
        assert first["kind"] == "angle_bound" and first["start_s"] == pytest.approx(trace["t"][above[0]])
        assert first["duration_s"] == pytest.approx(report["metrics"]["angle_bound_violations"]["time_s"])
        assert first["depth_rad"] == pytest.approx(float(np.max(trace["theta"] - trace["bound_high"])))
    # The same scenario with the ABLF keeps its bounds.
    assert hil_main(["simulate", str(scenario), "--out", str(tmp_path / "ablf"), "--no-plot", "--quiet"]) == 0


def test_fail_on_makes_an_optional_check_gate(tmp_path: Path) -> None:
    silence = str(ROOT / "scenarios" / "faults" / "status_silence.yaml")
    argv = ["run", silence, "--duration", "0.9", "--no-plot", "--quiet"]  # its expectations' windows end by 0.9 s
    assert hil_main([*argv, "--out", str(tmp_path / "a")]) == 0  # timeouts are reported, not gating
    report = json.loads((tmp_path / "a" / "report.json").read_text())
    assert report["verdict"] == "pass" and report["timeouts"] and report["reasons"][0].startswith("command timeout")
    assert hil_main([*argv, "--out", str(tmp_path / "b"), "--fail-on", "command_timeouts"]) == 1
    assert json.loads((tmp_path / "b" / "report.json").read_text())["checks"]["command_timeouts"]["gating"]


@pytest.mark.parametrize("flag", [["--fail-on", "bogus"], ["--fail-on", ""], ["--max-overrun-share", "2"]])
def test_bad_verdict_flags_are_one_line(flag: list[str], tmp_path: Path, capsys) -> None:
    assert hil_main(["run", CASE1, "--out", str(tmp_path), *flag]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("etcs-hil run: error: argument") and len(err[-1]) < 300


def test_junit_says_what_the_exit_code_says(tmp_path: Path) -> None:
    theta = np.full(50, 0.25)
    theta[10:14] = 0.55
    timeout = np.zeros(50)
    timeout[30:33] = 1
    verdict = judge(_trace(theta, timeout=timeout), PERIOD, extra=[Check("rejected_frames", False, "2 rejected")])
    path = tmp_path / "junit.xml"
    write_junit(str(path), verdict, suite="synthetic")
    suite = ElementTree.parse(path).getroot().find("testsuite")
    assert suite is not None
    cases = {case.get("name"): case for case in suite.iter("testcase")}
    assert set(cases) == {"angle_bound", "error_bound", "command_timeouts", "rejected_frames"}
    failed = {name for name, case in cases.items() if case.find("failure") is not None}
    assert failed == {"angle_bound", "error_bound"} and suite.get("failures") == "2"
    assert not verdict.passed and verdict.reasons[:2] == [c.message for c in verdict.checks[:2]]
    assert len(verdict.reasons) == 4  # the non-gating failures are said too
    timeouts = verdict.as_dict()["timeouts"]
    assert timeouts == [{"kind": "command_timeout", "start_s": 0.03, "duration_s": 0.003}]


@pytest.mark.parametrize("name", ["bus.log", "bus.asc", "bus.blf", "bus.trc", "bus.csv", "bus.log.gz", "bus.asc.gz"])
def test_log_suffix_picks_the_format(name: str, tmp_path: Path) -> None:
    log = tmp_path / name
    assert hil_main(["run", CASE1, "--duration", "0.05", "--out", str(tmp_path), "--log", str(log),
                     "--no-plot", "--quiet"]) == 0  # fmt: skip
    frames = list(can.LogReader(str(log)))
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["files"]["bus_log"] == str(log)
    # Every frame the emulator sent or received: 5 a period out (+ limits and fault status every 10), 2 in.
    statuses = [f for f in frames if f.arbitration_id == 0x110]
    assert len(statuses) == 51 and sum(f.arbitration_id == 0xF0 for f in frames) == 50
    if name.startswith("bus.log"):
        assert statuses[0].timestamp == PLANT_TIME_EPOCH_S  # plant time from 2000-01-01 UTC


def test_lockstep_candump_logs_are_byte_identical(tmp_path: Path) -> None:
    for run in ("a", "b"):
        assert hil_main(["run", CASE1, "--duration", "0.1", "--out", str(tmp_path / run), "--no-plot",
                         "--quiet"]) == 0  # fmt: skip
    assert (tmp_path / "a" / "bus.log").read_bytes() == (tmp_path / "b" / "bus.log").read_bytes()


@pytest.mark.parametrize("name", ["bus.txt2", "bus", "bus.blf.gz"])
def test_an_unwritable_log_format_is_refused_before_the_run(name: str, tmp_path: Path, capsys) -> None:
    assert hil_main(["run", CASE1, "--out", str(tmp_path), "--log", str(tmp_path / name)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("etcs-hil: error: --log") and "\n" not in err
    assert not (tmp_path / "report.json").exists()
