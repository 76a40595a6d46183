"""Logs in, verdicts out, with can-utils as the outside judge.

Why: a user records the firmware against the emulated throttle with ``candump -L``, converts
logs with can-utils, and gates CI on ``etcs-hil report``. So the emulator's own lock-step
log must be one that ``log2asc`` accepts (its timestamps once started at zero seconds,
which log2asc takes for "unset": it wrote a header before nearly every frame), and
``report`` over a candump capture of a lock-step run between two processes (wall-clock
timestamps, far from the cycle time) must count plant time and give the run's own metrics
and verdict.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import can
from canproc import IN_VM_ONLY, run_tool
from loops import LoopRuns, Resolution, compare_metrics, read_frames

from emulator.node import PLANT_TIME_EPOCH_S
from emulator.trace import Trace
from hil.cli import main as hil_main

pytestmark = IN_VM_ONLY

#: A frame line of log2asc's output: time, channel number, ID, Rx/Tx, d, DLC, data.
_ASC_FRAME = re.compile(r"^\s*\d+\.\d+\s+\d+\s+[0-9A-Fa-f]+x?\s+(Rx|Tx)\s+d\s+\d")


def test_log2asc_takes_the_emulators_lockstep_log(loop_runs: LoopRuns, work: Path) -> None:
    run = loop_runs.get("case1-lockstep")
    frames = list(can.LogReader(str(run.bus_log)))
    assert frames[0].timestamp == PLANT_TIME_EPOCH_S  # plant time from 2000-01-01 UTC, never zero seconds
    asc = work / "log2asc.asc"
    run_tool(["log2asc", "-I", str(run.bus_log), "-O", str(asc), "vcan0"])
    lines = asc.read_text().splitlines()
    headers = [line for line in lines if line.startswith("date ")]
    assert len(headers) == 1, f"expected one ASC header, but log2asc wrote {len(headers)}"
    assert sum(bool(_ASC_FRAME.match(line)) for line in lines) == len(frames)
    # python-can reads log2asc's file back to the same frames, in order.
    back = [(m.arbitration_id, bytes(m.data)) for m in can.LogReader(str(asc)) if not m.is_error_frame]
    assert back == [(m.arbitration_id, bytes(m.data)) for m in frames]


def test_report_of_a_lockstep_candump_capture_counts_plant_time(
    loop_runs: LoopRuns, work: Path, resolution: Resolution
) -> None:
    run = loop_runs.get("case1-lockstep")
    stamps = [frame.timestamp for frame in read_frames(run.candump_log)]
    assert stamps[-1] - stamps[0] > 2 * run.spec.duration_s  # wall time: far longer than the plant time
    out = work / "report-lockstep"
    junit = out / "junit.xml"
    argv = ["report", str(run.candump_log), "--scenario", str(run.spec.scenario), "--out", str(out),
            "--junit", str(junit), "--no-plot", "--quiet"]  # fmt: skip
    assert hil_main(argv) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["time_base"] == "cycle" and report["verdict"] == "pass", report["reasons"]
    trace = Trace.read_csv(out / "trace.csv")
    assert len(trace) == run.scenario.ticks + 1  # one row per period, and the final state
    assert (
        compare_metrics(run.report["metrics"], report["metrics"], run.trace, len(trace), run.period_s, resolution) == []
    )
    assert junit.read_text().count("<testcase") >= 5


def test_report_of_a_realtime_capture_uses_the_log_time(loop_runs: LoopRuns, work: Path) -> None:
    """A real-time capture keeps its timestamps; its scenario (25 Hz here) gives the period to expect.

    Its verdict is a pass when the VM held the loop's timing (:attr:`loops.LoopRun.held`).
    """
    run = loop_runs.get("case1-realtime")
    out = work / "report-realtime"
    argv = ["report", str(run.candump_log), "--scenario", str(run.spec.scenario), "--out", str(out), "--no-plot",
            "--quiet"]  # fmt: skip
    exit_code = hil_main(argv)
    report = json.loads((out / "report.json").read_text())
    assert report["time_base"] == "log", report
    if run.held:
        assert exit_code == 0 and report["verdict"] == "pass", report["reasons"]
    assert exit_code == {"pass": 0, "fail": 1}[report["verdict"]], report["reasons"]
    status = report["cycle_times"]["ETC_Status"]
    # Deadlines are absolute, so the statuses keep the period on average, unless the clock had to
    # re-base its schedule (a resync: the VM kept it from the CPU for periods on end, as with three
    # busy processes beside it, when 36 of 60 periods overran and the mean period was 53 ms). Never early.
    mean_s = status["mean_period_ms"] / 1e3
    assert mean_s > 0.9 * run.period_s, status
    if run.report["clock"]["resyncs"] == 0:
        assert abs(mean_s - run.period_s) < 0.1 * run.period_s, (status, run.report["clock"])
    # The DBC's cycle is 1 ms: a 25 Hz scenario does not keep it, which is said, and does not gate.
    assert report["checks"]["cycle_times"]["passed"] is False and not report["checks"]["cycle_times"]["gating"]
