"""Lock-step answers, arrival order, and a second rig on the bus (issue 6, defects 1, 2 and 7).

Why these matter: in lock-step a command answers the status before it. An ECU that once
sends a burst of extra commands, or answers after the emulator's wall timeout, must not
put the plant periods behind its controller for the rest of the run (it did: max |z1|
107 rad, 598 bound violations, exit code 0). Two commands in one sub-step must resolve
by arrival, not by which asks for more volts. And two rigs on one channel must stop,
not exit 0 with nonsense.
"""

from __future__ import annotations

import json
import os
import random
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.node import ControllerNode
from dbc.contract import COMMAND, STATUS, Contract, load_contract
from emulator.node import EmulatorNode
from emulator.runner import run_emulator
from etcs_common.errors import EXIT_BAD_INPUT, EXIT_FAILED
from tests.conftest import ROOT, SCENARIOS, case

BURST = 50


class BurstyEcu:
    """The reference controller, served in the emulator's thread, that misbehaves once.

    After status number ``burst_after`` it sends ``burst`` extra valid commands (fresh
    counters, same voltage) besides its answer; with ``late_after`` it holds one answer
    back until the emulator's next wait (an answer after a wall timeout).
    """

    def __init__(self, bus: can.BusABC, node: ControllerNode, *, burst_after: int | None = None,
                 late_after: int | None = None) -> None:  # fmt: skip
        self.bus, self.node = bus, node
        self.burst_after, self.late_after = burst_after, late_after
        self.statuses = 0
        self.held: list[can.Message] = []

    def serve(self) -> None:
        while (frame := self.bus.recv(0.0)) is not None:
            replies = self.node.on_message(frame)
            if frame.arbitration_id == 0x110 and replies:
                self.statuses += 1
            if self.late_after is not None and self.statuses == self.late_after and replies:
                self.held = replies  # answered only once the emulator gave up waiting
                self.late_after = None
                continue
            for reply in replies:
                self.bus.send(reply)
            if self.burst_after is not None and self.statuses == self.burst_after and replies:
                volts = self.node.last_output.voltage_v if self.node.last_output else 0.0
                for _ in range(BURST):
                    self.bus.send(self.node._command.encode({"Enable": 1.0, "VoltageRequest": volts}))
                self.burst_after = None


def run_with(ecu_kwargs: dict, contract: Contract, *, commands: str = "answers", wall_timeout_s: float = 0.05):
    scenario, params = case("case1")
    scenario = replace(scenario, duration_s=0.4)
    channel = f"lockstep-{random.getrandbits(32):08x}"
    emu_bus = can.Bus(interface="virtual", channel=channel, ignore_config=True)
    ecu_bus = can.Bus(interface="virtual", channel=channel, ignore_config=True)
    ecu = BurstyEcu(ecu_bus, ControllerNode(params, contract), **ecu_kwargs)

    def receive(timeout_s: float) -> can.Message | None:
        if (msg := emu_bus.recv(0.0)) is not None:
            return msg
        ecu.serve()
        msg = emu_bus.recv(min(timeout_s, 0.01))
        if msg is None and ecu.held and timeout_s <= 0.011:  # the emulator's wait ran out: answer now
            for reply in ecu.held:
                ecu_bus.send(reply)
            ecu.held = []
        return msg

    try:
        result = run_emulator(emu_bus, scenario, contract, "lockstep", receive=receive,
                              lockstep_wall_timeout_s=wall_timeout_s, lockstep_commands=commands)  # fmt: skip
    finally:
        emu_bus.shutdown()
        ecu_bus.shutdown()
    return scenario, result


def test_a_burst_of_extra_commands_is_dropped_and_counted(contract: Contract) -> None:
    scenario, result = run_with({"burst_after": 10}, contract)
    trace = result.trace
    assert result.completed and len(trace) == scenario.ticks + 1
    assert result.stale_commands == BURST
    assert result.clock.command_waits_timed_out == 0
    z1 = trace["z1"]
    assert np.max(np.abs(z1)) <= 0.3 + 1e-9  # never further than the initial step
    theta = trace["theta"]
    assert np.all((theta > trace["bound_low"]) & (theta < trace["bound_high"]))


def test_the_same_burst_in_stream_mode_puts_the_plant_behind(contract: Contract) -> None:
    """Why 'answers' is the default: 'stream' (the old behaviour) works off the backlog."""
    _, stream = run_with({"burst_after": 10}, contract, commands="stream")
    _, answers = run_with({"burst_after": 10}, contract)
    assert stream.stale_commands == 0
    # Each of the 50 extra commands advanced one period of its own: the loop answered
    # statuses 50 periods old from then on, and tracked worse.
    late = np.abs(stream.trace["z1"][100:]).max()
    on_time = np.abs(answers.trace["z1"][100:]).max()
    assert late > 2 * on_time


def test_an_answer_after_the_wall_timeout_answers_no_status(contract: Contract) -> None:
    _, result = run_with({"late_after": 20}, contract, wall_timeout_s=0.02)
    assert result.clock.command_waits_timed_out >= 1
    assert result.stale_commands >= 1
    assert result.completed


def test_of_two_commands_in_one_substep_the_later_wins(contract: Contract) -> None:
    scenario, _ = case("case1")
    encoder = contract.encoder(COMMAND)
    for first, second in ((3.0, 1.0), (1.0, 3.0)):
        node = EmulatorNode(scenario, contract, lambda m: None)
        node.publish()
        assert node.handle(encoder.encode({"Enable": 1, "VoltageRequest": first}), 0.00045)
        assert node.handle(encoder.encode({"Enable": 1, "VoltageRequest": second}), 0.00045)
        node.advance()
        assert node.command.voltage_v == second


def test_a_command_sent_before_the_status_is_stale(contract: Contract) -> None:
    scenario, _ = case("case1")
    node = EmulatorNode(scenario, contract, lambda m: None)
    node.publish()
    encoder = contract.encoder(COMMAND)
    early = encoder.encode({"Enable": 1, "VoltageRequest": 2.0}, timestamp=time.time() - 0.01)
    assert not node.handle(early, 0.0, not_before=time.time())
    assert node.stale_commands == 1 and node.commands_this_period == 0
    fresh = encoder.encode({"Enable": 1, "VoltageRequest": 2.0}, timestamp=time.time() + 0.001)
    assert node.handle(fresh, 0.0, not_before=time.time())
    # A timestamp on another clock (a hardware adapter's) cannot be judged: accepted.
    other_clock = encoder.encode({"Enable": 1, "VoltageRequest": 2.0}, timestamp=12.5)
    assert node.handle(other_clock, 0.0, not_before=time.time())


def test_a_second_emulator_on_the_bus_stops_the_run(contract: Contract) -> None:
    scenario, _ = case("case1")
    frames: list[can.Message] = []
    other = EmulatorNode(scenario, contract, frames.append)  # the other rig's frames, as they would reach us
    for _ in range(6):  # a rig that started earlier: its counters differ from ours
        other.publish()
        other.advance()
    node = EmulatorNode(scenario, contract, lambda m: None)
    node.publish()
    for frame in frames:
        node.handle(frame)
    assert node.abort is not None and node.abort.exit_code == EXIT_BAD_INPUT
    assert "another node sends this emulator's frames" in node.abort.reason
    assert len(node.abort.reason) < 220  # two of the message names, the rest counted (it was 328 characters)


def test_an_abort_line_stays_one_line_within_300_characters(capsys) -> None:
    from emulator.trace import COLUMNS, Trace
    from etcs_common.errors import Abort
    from hil.results.outputs import end_of_run

    trace = Trace(np.zeros((3, len(COLUMNS))))
    assert end_of_run("etcs-emulator", trace, 1.0, Abort("x" * 1000, 2), written=True) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and len(err) <= 301 and err.rstrip().endswith("everything up to there is written)")


def test_a_second_sender_line_quoted_and_cut_to_fit_keeps_its_diagnosis(capsys) -> None:
    """``run`` quotes its controller child's line in its own, cut to fit 300 characters: the diagnosis comes first.

    A CI run under load had the controller see 8 frames of 2 messages: the evidence grew, and the cut
    fell inside "two rigs on one channel", which then was at the line's end.
    """
    from dbc.contract import ReceiveStats
    from emulator.trace import COLUMNS, Trace
    from etcs_common.errors import Abort
    from hil.results.outputs import end_of_run

    stats = ReceiveStats(foreign_own_frames={"ETC_ControllerDiag": 123456, "ETC_Command": 654321, "X": 7},
                         foreign_sequence=99999)  # fmt: skip
    for line in (stats.second_sender_line("controller"),
                 ReceiveStats(interleaved_sequence=99999, interleaved_message="ETC_Command" * 5).second_sender_line(
                     "emulator")):  # fmt: skip
        assert line.startswith("two rigs on one channel? ")
        end_of_run("etcs-hil", Trace(np.zeros((3, len(COLUMNS)))), 3.0, Abort(f"etcs-controller exited with 2: {line}",
                   EXIT_BAD_INPUT), written=True)  # fmt: skip
        err = capsys.readouterr().err
        assert len(err) <= 301 and "two rigs on one channel?" in err, err


def test_its_own_frames_looped_back_are_not_a_second_emulator(contract: Contract) -> None:
    scenario, _ = case("case1")
    sent: list[can.Message] = []
    node = EmulatorNode(scenario, contract, sent.append)
    for _ in range(20):
        node.publish()
        for frame in list(sent):
            node.handle(frame)  # udp_multicast hands a node its own frames back
        sent.clear()
        node.advance()
    assert node.abort is None and node.receiver.stats.foreign_own_frames == {}


def test_two_ecus_answering_one_emulator_stop_it(contract: Contract) -> None:
    """Their commands' counters interleave two sequences: the emulator sees two senders."""
    scenario, _ = case("case1")
    node = EmulatorNode(scenario, contract, lambda m: None)
    first, second = contract.encoder(COMMAND), contract.encoder(COMMAND)
    second.counter = 7  # an ECU started at another time
    for _ in range(4):
        node.publish()
        for encoder in (first, second):
            node.handle(encoder.encode({"Enable": 1, "VoltageRequest": 0.5}))
        if node.abort is not None:
            break
        node.advance()
    assert node.abort is not None and node.abort.exit_code == EXIT_BAD_INPUT
    assert "two nodes send ETC_Command on the bus" in node.abort.reason


@settings(max_examples=200, deadline=None)
@given(gaps=st.lists(st.integers(min_value=0, max_value=6), min_size=10, max_size=200))
def test_one_sender_that_loses_frames_is_not_two(gaps: list[int]) -> None:
    """Up to 6 frames lost at a time (two gaps in a row never add up to 15): never two senders."""
    contract = load_contract()
    receiver = contract.receiver([COMMAND])
    encoder = contract.encoder(COMMAND)
    for gap in gaps:
        encoder.counter = (encoder.counter + gap) % 16
        receiver.receive(encoder.encode({"Enable": 1, "VoltageRequest": 0.5}))
    assert not receiver.stats.second_sender and receiver.stats.interleaved_sequence == 0


def test_a_second_controller_on_the_bus_raises(contract: Contract) -> None:
    from etcs_common.errors import BusConflictError

    _, params = case("case1")
    ours, theirs = ControllerNode(params, contract), ControllerNode(params, contract)
    status = contract.encoder(STATUS)
    with pytest.raises(BusConflictError, match="another node sends this controller's frames"):
        for _ in range(5):
            for reply in theirs.on_message(status.encode({"ThrottleAngle": 0.1})):
                ours.on_message(reply)


# -- across processes (real OS sockets: python-can's udp_multicast) ---------------------

pytest.importorskip("msgpack", reason="python-can's udp_multicast needs msgpack: pip install -e '.[test]'")


def _group() -> tuple[str, int]:
    """A group and port of this test's own (two groups on one port cross-talk on Linux)."""
    from etcs_common.cli import private_multicast_group

    return private_multicast_group()


def _etcs(*argv: str) -> list[str]:
    return [sys.executable, "-m", *argv]


@pytest.mark.parametrize("spacing_s", [0.0, 0.0005], ids=["back-to-back", "spread"])
def test_a_burst_from_a_separate_process_is_dropped(contract: Contract, tmp_path: Path, spacing_s: float) -> None:
    """etcs-emulator in its own process; this process is an ECU that bursts once.

    Across processes the race is real: a burst frame that arrives after the emulator
    published its next status is, to the emulator, that status's answer (nothing in the
    frame says otherwise). The ECU serves like ``controller.node.serve``, answering only
    the newest status it has queued, so such a period shows up as a skipped status on
    the ECU's side. Every command is accounted for: stale + skipped == BURST exactly,
    and a lasting lag (the ECU answering old statuses) would break the equality. The
    spread burst (one frame every 0.5 ms) makes that race happen on purpose.
    """
    group, port = _group()
    _, params = case("case1")
    ecu_bus = can.Bus(interface="udp_multicast", channel=group, port=port, ignore_config=True)
    node = ControllerNode(params, contract)
    emulator = subprocess.Popen(
        _etcs("hil.commands.emulator", str(SCENARIOS / "case1.yaml"), "-i", "udp_multicast", "-c", group,
              "--bus-kwargs", f"port={port}", "--clock", "lockstep", "--duration", "0.3", "--out", str(tmp_path),
              "--quiet", "--no-plot", "--lockstep-timeout", "5"),
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=os.environ.copy(),
    )  # fmt: skip
    command_id = contract.message(COMMAND).frame_id
    burst_sent = False
    try:
        deadline = time.monotonic() + 120
        while emulator.poll() is None and time.monotonic() < deadline:
            batch = [frame] if (frame := ecu_bus.recv(0.05)) is not None else []
            while batch and (more := ecu_bus.recv(0.0)) is not None:
                batch.append(more)
            # (udp_multicast loops our own commands back, the burst too)
            replies = node.on_batch([frame for frame in batch if frame.arbitration_id != command_id])
            for reply in replies:
                ecu_bus.send(reply)
            if replies and node.counters.statuses >= 10 and not burst_sent:
                volts = node.last_output.voltage_v if node.last_output else 0.0
                for _ in range(BURST):
                    ecu_bus.send(node._command.encode({"Enable": 1.0, "VoltageRequest": volts}))
                    time.sleep(spacing_s)
                burst_sent = True
        _, err = emulator.communicate(timeout=30)
    finally:
        emulator.kill()
        ecu_bus.shutdown()
    report = json.loads((tmp_path / "report.json").read_text())
    skipped = node.counters.skipped_statuses
    assert burst_sent and report["completed"]
    assert report["bus"]["stale_commands"] == BURST - skipped
    assert report["clock"]["command_waits_timed_out"] == 0
    if spacing_s:
        # Each burst frame that came after a status advanced the plant on the held voltage,
        # open loop for those periods: the race happened, and the verdict may fail on it.
        assert 0 < skipped < BURST and emulator.returncode in (0, 1), err
        return
    # The burst is commands with no status to answer: the firmware fails on it, the plant did not.
    assert emulator.returncode == 1, err
    assert [name for name, c in report["checks"].items() if not c["passed"] and c["gating"]] == [
        "commands_without_status"
    ]
    metrics = report["metrics"]
    assert metrics["angle_bound_violations"]["samples"] == 0
    assert metrics["error_bound_violations"]["samples"] == 0
    assert metrics["max_abs_error_rad"] <= 0.3 + 2e-4


def _two_runs(argv: list[str], tmp_path: Path) -> tuple[list[int], list[tuple[str, str]]]:
    """Two ``etcs-hil run ARGV`` at once, each with its own --out: exit codes and (stdout, stderr)."""
    runs = [
        subprocess.Popen(_etcs("hil.cli", "run", *argv, "--out", str(tmp_path / f"rig{i}")), cwd=ROOT,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=os.environ.copy())
        for i in range(2)
    ]  # fmt: skip
    outcomes = [run.communicate(timeout=180) for run in runs]
    return [run.returncode for run in runs], outcomes


def test_two_rigs_on_one_channel_both_stop(tmp_path: Path) -> None:
    """Two ``etcs-hil run`` on the same multicast group at once: each sees the other."""
    group, port = _group()
    argv = [str(SCENARIOS / "case1.yaml"), "-i", "udp_multicast", "-c", group, "--bus-kwargs", f"port={port}",
            "--clock", "realtime", "--duration", "3"]  # fmt: skip
    codes, outcomes = _two_runs(argv, tmp_path)
    # The first rig to see four of the other's frames in sequence stops; the other then
    # may have seen fewer, and finishes saying so (never silently).
    assert EXIT_BAD_INPUT in codes, outcomes
    for code, (_, err) in zip(codes, outcomes, strict=True):
        line = err.strip().splitlines()[-1]
        if code == EXIT_BAD_INPUT:
            assert "two rigs on one channel" in line, err
        else:
            # 1: its checks failed (a loaded machine kept its clock from 1 ms, or the other rig's frames
            # moved its plant before it stopped): its verdict is not this test's business, saying so is.
            assert code in (0, 1) and "warning: another node sent" in line, err


def test_two_runs_without_a_channel_get_private_groups(tmp_path: Path) -> None:
    """Without ``-c``, each ``run`` on udp_multicast picks its own group and port: no collision."""
    argv = [str(SCENARIOS / "case1.yaml"), "-i", "udp_multicast", "--duration", "0.5", "--no-plot"]
    codes, outcomes = _two_runs([*argv, "--clock", "realtime"], tmp_path)
    reports = []
    for i, (code, (_, err)) in enumerate(zip(codes, outcomes, strict=True)):
        assert code in (0, 1), err  # 1: a loaded machine kept neither clock at 1 ms (not this test's business)
        reports.append(json.loads((tmp_path / f"rig{i}" / "report.json").read_text()))
    for report in reports:
        assert report["channel"].startswith("239.74.") and 43200 <= report["bus_kwargs"]["port"] < 63200, report
    assert (reports[0]["channel"], reports[0]["bus_kwargs"]) != (reports[1]["channel"], reports[1]["bus_kwargs"])
    for report in reports:
        assert report["bus"]["emulator_receive"]["foreign_own_frames"] == {}
        assert report["bus"]["emulator_receive"]["rejected"] == {}


def test_a_plant_state_that_becomes_non_finite_aborts_the_run_and_keeps_the_rows(contract: Contract) -> None:
    """A model the YAML rules would refuse (J = 1e-300 kg m²), built by hand: the node stops cleanly."""
    scenario, _ = case("case1")
    scenario = replace(scenario, duration_s=0.05)
    node = EmulatorNode(scenario, contract, lambda m: None)
    node.model = replace(node.model, params=replace(node.model.params, inertia_kg_m2=1e-300))
    encoder = contract.encoder(COMMAND)
    while not node.finished and node.abort is None:
        node.publish()
        node.handle(encoder.encode({"Enable": 1, "VoltageRequest": 12.0}))
        node.advance()
    node.finish()
    assert node.abort is not None and node.abort.exit_code == EXIT_FAILED
    assert "non-finite" in node.abort.reason and len(node.abort.reason) < 300
    trace = node.recorder.trace()
    assert len(trace) == node.tick + 1  # every period up to the last finite state, and that state
    assert np.all(np.isfinite(trace["theta"])) and np.all(np.isfinite(trace["omega"]))


def test_a_stalled_lockstep_rig_is_the_same_run_as_an_idle_one(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """``run --clock lockstep`` with its ECU in a child: a 1 s stall of the emulator changes nothing.

    The bus is silent while a lock-step emulator computes, for as long as the machine makes
    it; the child's bus-silence watchdog (0.5 s by default) must not take it to its safe
    state then (it did in the VM beside a busy host), or the run differs from the same run
    on an idle machine.
    """
    from hil.cli import main as hil_main

    def run(out: Path) -> tuple[dict[str, Any], np.ndarray]:
        group, port = _group()
        argv = ["run", str(SCENARIOS / "case1.yaml"), "-i", "udp_multicast", "-c", group, "--bus-kwargs",
                f"port={port}", "--clock", "lockstep", "--duration", "0.1", "--out", str(out), "--no-plot",
                "--quiet"]  # fmt: skip
        assert hil_main(argv) == 0
        return json.loads((out / "report.json").read_text()), np.loadtxt(out / "trace.csv", delimiter=",", skiprows=1)

    calm_report, calm = run(tmp_path / "calm")
    advance = EmulatorNode.advance

    def stalling_advance(node: EmulatorNode) -> None:
        if node.tick == 50:
            time.sleep(1.0)
        advance(node)

    monkeypatch.setattr(EmulatorNode, "advance", stalling_advance)
    stalled_report, stalled = run(tmp_path / "stalled")
    assert stalled_report["clock"]["wall_s"] > 1.0  # the stall happened
    assert stalled_report["controller_node"]["safe_commands"] == {}, stalled_report["controller_node"]
    assert np.array_equal(stalled, calm, equal_nan=True)
    assert calm_report["controller_node"]["safe_commands"] == {}
