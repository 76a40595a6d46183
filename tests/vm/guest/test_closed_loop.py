"""``etcs-emulator`` and ``etcs-controller`` as two processes on a real vcan0, recorded by candump.

Why: "test ECU firmware against the emulated throttle on vcan0" holds only if the loop
closes across the kernel's SocketCAN between separate processes, and if what a tool we
did not write records on the bus tells the same story as the emulator's own files. So
each run is recorded by ``candump -L`` and checked three ways: the run itself (every
period commanded, nothing rejected, the loop tracks), the candump file decoded with our
DBC (same rows and metrics as trace.csv and report.json, to the codec's resolution),
and ``cantools decode`` (every contract frame in both log flavours decodes).
"""

from __future__ import annotations

import re
from collections import Counter
from pathlib import Path
from typing import Any

import pytest
from canproc import IN_VM_ONLY, cantools_cli
from loops import (
    CONTROLLER_IDLE_TIMEOUT_S,
    SPECS,
    LoopRun,
    LoopRuns,
    Resolution,
    answers_after_the_run,
    assert_clock_guarantees,
    compare_metrics,
    compare_traces,
    contract_ids,
    controller_ids,
    frame_multiset,
    on_plant_time,
    read_frames,
)

from dbc.contract import COMMAND, Contract, dbc_path
from hil.logs.trace import trace_from_log
from hil.results.metrics import compute_metrics

pytestmark = IN_VM_ONLY

KEYS = list(SPECS)


@pytest.mark.parametrize("key", KEYS)
def test_two_processes_close_the_loop(
    loop_runs: LoopRuns, key: str, figures: dict[str, Any], contract: Contract
) -> None:
    """Every period is commanded by the other process, nothing is rejected, the throttle tracks.

    In real time the tracking is judged when the VM held the loop's timing
    (:attr:`loops.LoopRun.held`); when it did not, the run's exit code must still be its
    verdict's, and the ETB's command timeout may have fired only then. The controller's
    longest silence is in the VM figures either way.
    """
    run = loop_runs.get(key)
    report, ticks = run.report, run.scenario.ticks
    clock, bus = report["clock"], report["bus"]
    controller = run.controller_report
    figures.setdefault(run.spec.clock, {})[key] = {
        **clock, "longest_command_gap_ms": 1e3 * run.longest_command_gap_s,
        "skipped_statuses": controller["skipped_statuses"], "tracking_judged": run.held,
    }  # fmt: skip
    assert bus["completed"], run.logs
    assert clock["periods"] == ticks, clock
    received = bus["emulator_receive"]
    assert received["rejected"] == {}, received
    assert received["lost_frames"] == 0, received
    # Every status was answered, or (real time, after a stall) counted as skipped by the
    # controller, which answers only the newest of a backlog; every command it sent arrived,
    # but for the last ones, sent after the emulator's last period (answers_after_the_run):
    # the answer to the final state, and in real time perhaps a late answer to the last tick.
    assert controller["statuses"] + controller["skipped_statuses"] in (ticks, ticks + 1), controller
    accepted = received["accepted"].get("ETC_Command")
    after = answers_after_the_run(run, contract)
    assert controller["commands"] + sum(controller["safe_commands"].values()) == accepted + after[COMMAND], (
        controller, received, after,
    )  # fmt: skip
    metrics = report["metrics"]
    assert run.emulator_rc == {"pass": 0, "fail": 1}[report["verdict"]], report["reasons"]
    if run.spec.clock == "lockstep":
        assert accepted == ticks, received
        assert clock["command_waits_timed_out"] == 0, clock
        assert bus["stale_commands"] == 0, bus
    else:
        assert_clock_guarantees(clock, run.scenario.duration_s)
        if metrics["command_timeout_time_s"] > 0.0:
            assert not run.held, (
                f"a command timeout, but the controller was silent {run.longest_command_gap_s:.3f} s at most"
            )
    if not run.held:
        return  # the VM kept the loop from the CPU: its tracking says nothing of ours
    assert run.emulator_rc == 0, report["reasons"]
    assert metrics["angle_bound_violations"]["samples"] == 0, metrics
    assert metrics["error_bound_violations"]["samples"] == 0, metrics
    assert metrics["command_timeout_time_s"] == 0.0, metrics
    last = metrics["windows"][-1]  # the step or the sine (real-time runs hold first)
    assert last["settling_time_s"] is not None, metrics
    assert metrics["final_abs_error_rad"] < last["settling_band_rad"], metrics


@pytest.mark.parametrize("key", KEYS)
@pytest.mark.parametrize("log", ["candump", "python-can"])
def test_the_bus_record_gives_the_reports_metrics(
    loop_runs: LoopRuns, key: str, log: str, contract: Contract, resolution: Resolution
) -> None:
    """candump's file (and the emulator's own python-can log, with `` R``/`` T``) rebuild the run.

    Decoded with our DBC by :func:`trace_from_log`, its rows equal trace.csv rounded to
    the signals' LSBs, and :func:`compute_metrics` on it equals report.json within the
    tolerances those LSBs allow (see :func:`loops.compare_metrics`). Time is the status
    count times the period: candump stamps wall time, lock-step's is not plant time.
    """
    run = loop_runs.get(key)
    path = run.candump_log if log == "candump" else run.bus_log
    decoded = trace_from_log(path, contract)
    assert decoded.unreadable is None, decoded.unreadable
    assert decoded.receive.rejected == {}, decoded.receive.as_dict()
    assert decoded.receive.lost_frames == 0, decoded.receive.as_dict()
    assert len(decoded.trace) == run.scenario.ticks + 1  # one status per period, and the final state
    rebuilt = on_plant_time(decoded.trace, run.period_s)
    assert compare_traces(run.trace, rebuilt, resolution) == []
    if not resolution.carries(run.trace):
        # Only a plate the VM's stalls sent flying leaves the DBC's range; the bus then carries
        # the range's edge, and metrics from it are not the trace's.
        assert not run.held, "the plate left the DBC's range in a run the VM held the timing of"
        return
    metrics = compute_metrics(rebuilt, run.scenario)
    problems = compare_metrics(run.report["metrics"], metrics, run.trace, len(rebuilt), run.period_s, resolution)
    assert problems == []


@pytest.mark.parametrize("key", KEYS)
def test_candump_saw_every_frame_the_emulator_logged(loop_runs: LoopRuns, key: str, contract: Contract) -> None:
    """The emulator's log and candump's hold the same frames: both really crossed vcan0.

    On top, candump holds the controller's last answers, sent after the emulator's last
    period (:func:`loops.answers_after_the_run`): its answer to the final state, and in
    real time perhaps a late answer to the last tick's status; nothing else.
    """
    run = loop_runs.get(key)
    dumped = frame_multiset(read_frames(run.candump_log))
    logged = frame_multiset(read_frames(run.bus_log))
    assert logged - dumped == Counter(), "frames in the emulator's log that never crossed vcan0"
    names = contract_ids(contract)
    extra = Counter(names.get(frame_id, hex(frame_id)) for (frame_id, _, _) in (dumped - logged).elements())
    after = answers_after_the_run(run, contract)  # the controller's last answers, and no more of them than allowed
    assert extra == after, (extra, after)
    # The emulator's log marks what it received R and what it sent T (on vcan0 SocketCAN
    # flags both as the local host's own).
    controllers = controller_ids(contract)
    directions = Counter((f.arbitration_id in controllers, f.direction) for f in read_frames(run.bus_log))
    assert set(directions) == {(True, "R"), (False, "T")}, directions  # (from the controller, R/T)


def test_cantools_decodes_every_contract_frame(loop_runs: LoopRuns, contract: Contract, work: Path) -> None:
    """``cantools decode etcs.dbc`` reads both log flavours and decodes every contract frame.

    One cantools process reads every run's candump file and one python-can log (its
    start costs ~10 s in the VM); its output keeps one line per input line. Each
    ETC_Status's ThrottleAngle as cantools prints it equals our decoder's.
    """
    names = contract_ids(contract)
    sources: list[tuple[str, Path, LoopRun]] = []
    for key in KEYS:
        run = loop_runs.get(key)
        sources.append((f"{key} candump", run.candump_log, run))
    # python-can's flavour (`` R``/`` T``) once: the shortest log, as decoding costs ~2 ms a line here.
    run = loop_runs.get("case1-realtime")
    sources.append(("case1-realtime python-can", run.bus_log, run))
    lines: list[str] = []
    owner: list[tuple[str, LoopRun] | None] = []
    for label, path, run in sources:
        lines.append(f"# {label}")
        owner.append(None)
        for line in path.read_text().splitlines():
            lines.append(line)
            owner.append((label, run))
    stdin = work / "cantools-decode.in"
    stdin.write_text("\n".join(lines) + "\n")
    output = cantools_cli(["decode", "--single-line", str(dbc_path())], work / "cantools-decode.out", stdin=stdin)
    decoded = output.splitlines()
    assert len(decoded) == len(lines), f"expected {len(lines)} output lines, but got {len(decoded)}"
    per_source: dict[str, list[float]] = {label: [] for label, _, _ in sources}
    frame_id = re.compile(r"^\(\S+\) \S+ ([0-9A-F]{3})#")
    problems: list[str] = []
    for given, out, who in zip(lines, decoded, owner, strict=True):
        if who is None:
            continue
        match = frame_id.match(given)
        assert match is not None, given
        name = names.get(int(match.group(1), 16))
        if name is None:
            continue
        if not out.startswith(f"{given} :: {name}("):
            problems.append(f"{who[0]}: {out}")
            continue
        if name == "ETC_Status":
            angle = re.search(r"ThrottleAngle: (\S+) rad", out)
            assert angle is not None, out
            per_source[who[0]].append(float(angle.group(1)))
    assert problems[:5] == [], f"{len(problems)} frames not decoded"
    for label, path, run in sources:
        ours = trace_from_log(path, contract).trace["theta"]
        assert len(per_source[label]) == run.scenario.ticks + 1, label
        assert list(ours) == pytest.approx(per_source[label], abs=1e-12), label


@pytest.mark.parametrize("key", KEYS)
def test_a_controller_started_first_answers_every_status_then_leaves_on_its_own(loop_runs: LoopRuns, key: str) -> None:
    """The usual order (controller up before the emulator) works, and the controller's idle timeout:

    in case1-lockstep it idled longer than its idle timeout before the first frame and
    must still have been there; in every run it handled each status (answered it, or in
    real time skipped it for a newer one) and, once the emulator was gone, left by itself
    with exit code 0 (not killed).
    """
    run = loop_runs.get(key)
    assert run.controller_alive_at_emulator_start
    assert run.emulator_started_at - run.controller_ready_at >= run.spec.controller_head_start_s
    if key == "case1-lockstep":
        assert run.spec.controller_head_start_s > CONTROLLER_IDLE_TIMEOUT_S
    # Every status, the final state's included (its answer is not waited for). In real
    # time a stall of the VM can hand the controller two statuses at once: it answers the
    # newest and counts the older one as skipped (a stale answer would only be discarded
    # by the emulator); a lock-step emulator never sends a status before its answer.
    ticks, controller = run.scenario.ticks, run.controller_report
    skipped = controller["skipped_statuses"]
    if run.spec.clock == "lockstep":
        assert skipped == 0, controller
    assert controller["statuses"] + skipped == ticks + 1, controller
    assert controller["commands"] + sum(controller["safe_commands"].values()) == controller["statuses"], controller
    if run.held:  # a plate the VM's stalls sent through its bounds takes the ECU to its safe state, rightly
        assert controller["safe_commands"] == {}, controller
    assert controller["receive"]["rejected"] == {}, controller
    assert run.controller_rc == 0, run.logs
