"""The loop closed over a real python-can virtual bus: both clocks, all cases, repeatability."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import can
import numpy as np
import pytest

from controller.node import ControllerNode
from dbc.contract import COMMAND, Contract
from emulator.node import EmulatorNode
from emulator.runner import run_emulator
from hil.logs.trace import trace_from_log
from hil.offline.simulate import simulate
from hil.results.metrics import compute_metrics
from hil.rig.closed_loop import run_virtual
from tests.conftest import CASES, SCENARIOS, case

# Real time runs are shortened (the suite must stay quick); case 2 keeps its shift.
REALTIME_SECONDS = {"case1": 0.4, "case2": 0.9, "case3": 0.4}


def assert_inside_bounds(trace) -> None:
    theta, z1 = trace["theta"], trace["z1"]
    assert np.all((theta > trace["bound_low"]) & (theta < trace["bound_high"]))
    assert np.all(
        (z1 > trace["bound_low"] - trace["envelope_low"]) & (z1 < trace["bound_high"] - trace["envelope_high"])
    )


@pytest.mark.parametrize("name", CASES)
def test_lockstep_closes_the_loop_like_the_simulation(name: str, contract: Contract, tmp_path: Path) -> None:
    scenario, params = case(name)
    run = run_virtual(scenario, params, contract, "lockstep", log_path=tmp_path / "bus.log")
    trace = run.emulator.trace
    assert run.emulator.completed and len(trace) == scenario.ticks + 1
    assert run.emulator.receive["rejected"] == {} and run.controller["safe_commands"] == {}
    assert run.controller["statuses"] == scenario.ticks
    assert_inside_bounds(trace)
    ours = compute_metrics(trace, scenario)
    paper = compute_metrics(simulate(scenario, params).trace, scenario)
    # Same plant, same law; the bus adds 1 kHz sampling and the codec's resolution.
    assert ours["settling_time_s"] == pytest.approx(paper["settling_time_s"], abs=0.01)
    assert ours["max_abs_error_rad"] == pytest.approx(paper["max_abs_error_rad"], abs=2e-3)
    assert ours["overshoot_pct"] <= paper["overshoot_pct"] + 1.0
    # The bus log says the same as the emulator's memory.
    from_log = trace_from_log(tmp_path / "bus.log", contract)
    assert from_log.unreadable is None and from_log.receive.rejected_total == 0
    logged = compute_metrics(from_log.trace, scenario)
    assert logged["settling_time_s"] == pytest.approx(ours["settling_time_s"], abs=2 * scenario.control_period_s)
    assert logged["max_abs_error_rad"] == pytest.approx(ours["max_abs_error_rad"], abs=1e-4)
    assert logged["angle_bound_violations"] == ours["angle_bound_violations"]
    assert len(from_log.trace) == len(trace)  # the final state is on the bus too: every row is in the log


@pytest.mark.parametrize("name", CASES)
def test_realtime_closes_the_loop(name: str, contract: Contract) -> None:
    """What the real-time clock guarantees, however loaded the machine is.

    Not that the machine is fast: on a loaded CI machine periods overrun and the clock
    re-bases. It guarantees one period per tick, plant time k T, never early, every
    wake-up's lateness recorded, overruns and resyncs counted; and the controller,
    served in the emulator's thread, answers every status.
    """
    scenario, params = case(name)
    scenario = replace(scenario, duration_s=REALTIME_SECONDS[name])
    run = run_virtual(scenario, params, contract, "realtime")
    clock, trace = run.emulator.clock, run.emulator.trace
    assert clock.periods == scenario.ticks and len(clock.lateness_ns) == clock.periods
    assert np.array_equal(trace["t"], np.arange(len(trace)) * scenario.control_period_s)
    # Absolute deadlines: the last one is (ticks) periods after the start, so never early.
    assert clock.wall_s >= scenario.duration_s - scenario.control_period_s
    assert min(clock.lateness_ns) >= 0
    assert 0 <= clock.resyncs <= clock.overruns <= clock.periods
    summary = clock.summary()
    assert summary["overruns"] == clock.overruns and "period_error_p99_us" in summary
    assert run.emulator.receive["rejected"] == {}
    assert run.emulator.receive["accepted"]["ETC_Command"] >= 0.9 * scenario.ticks
    assert_inside_bounds(trace)


@pytest.mark.parametrize("name", CASES)
def test_realistic_plant_over_the_bus(name: str, contract: Contract) -> None:
    from controller.params import load_controller_params
    from emulator.scenario import load_scenario

    path = SCENARIOS / "realistic" / f"{name}.yaml"
    scenario, params = load_scenario(path), load_controller_params(path)
    run = run_virtual(scenario, params, contract, "lockstep")
    assert_inside_bounds(run.emulator.trace)
    assert np.max(np.abs(run.emulator.trace["u_applied"])) <= 12.0
    assert run.emulator.impacts == 0


def test_lockstep_runs_are_bit_for_bit_repeatable(contract: Contract, tmp_path: Path) -> None:
    scenario, params = case("case2")
    scenario = replace(scenario, duration_s=1.0)
    paths = []
    for i in range(2):
        run = run_virtual(scenario, params, contract, "lockstep", log_path=tmp_path / f"bus{i}.log")
        paths.append(tmp_path / f"trace{i}.csv")
        run.emulator.trace.write_csv(paths[-1])
    assert paths[0].read_bytes() == paths[1].read_bytes()
    assert (tmp_path / "bus0.log").read_bytes() == (tmp_path / "bus1.log").read_bytes()


def test_without_a_controller_the_timeout_returns_the_throttle_to_limp_home(contract: Contract) -> None:
    scenario, _ = case("case1")
    scenario = replace(scenario, duration_s=1.0, plant=replace(scenario.plant, profile="realistic"))
    bus = can.Bus(interface="virtual", channel="lonely-emulator", ignore_config=True)
    try:
        result = run_emulator(bus, scenario, contract, "lockstep", lockstep_wall_timeout_s=0.0)
    finally:
        bus.shutdown()
    trace = result.trace
    timeout_rows = np.nonzero(trace["command_timeout"] > 0)[0]
    assert timeout_rows[0] == round(scenario.command_timeout_s / scenario.control_period_s)
    assert np.all(trace["u_applied"] == 0.0)
    assert trace["theta"][-1] == pytest.approx(scenario.plant.params.limp_home_angle_rad, abs=1e-3)
    assert result.clock.command_waits_timed_out == scenario.ticks


def test_emulator_rejects_bad_commands_and_keeps_the_last_good_one(contract: Contract) -> None:
    scenario, _ = case("case1")
    sent: list[can.Message] = []
    node = EmulatorNode(scenario, contract, sent.append)
    encoder = contract.encoder(COMMAND)
    good = encoder.encode({"Enable": 1, "VoltageRequest": 1.5})
    node.publish()
    assert node.handle(good)
    node.advance()
    assert node.applied_v == 1.5
    bad_crc = can.Message(arbitration_id=good.arbitration_id, is_extended_id=False,
                          data=bytes([good.data[0] ^ 0xFF]) + bytes(good.data[1:]))  # fmt: skip
    node.publish()
    assert not node.handle(bad_crc)
    assert not node.handle(good)  # replayed: stale counter
    node.advance()
    assert node.applied_v == 1.5  # zero-order hold of the last valid command
    node.publish()
    status = contract.message("ETC_Status").decode(bytes(sent[-1].data))
    assert status["CommandRejected"] == 1
    assert node.receiver.stats.rejected == {f"{COMMAND}:crc": 1, f"{COMMAND}:stale_counter": 1}


def test_command_arriving_mid_period_applies_from_its_substep(contract: Contract) -> None:
    scenario, _ = case("case1")
    early = EmulatorNode(scenario, contract, lambda m: None)
    late = EmulatorNode(scenario, contract, lambda m: None)
    for node, offset in ((early, 0.0), (late, 0.0005)):
        node.publish()
        node.handle(contract.encoder(COMMAND).encode({"Enable": 1, "VoltageRequest": 0.5}), offset)
        node.advance()
    assert early.omega > late.omega > 0  # half a period less of the same push


def test_controller_commands_motor_off_without_a_reference(contract: Contract) -> None:
    _, params = case("case1")
    node = ControllerNode(params, contract)
    status = contract.encoder("ETC_Status").encode({"ThrottleAngle": 0.1})
    reply = node.on_message(status)[-1]  # the diag (with the fail-safe reason), then the command
    command = contract.message(COMMAND).decode(bytes(reply.data), decode_choices=False)
    assert command["Enable"] == 0 and command["VoltageRequest"] == 0
    assert node.counters.safe_commands == {"no_fresh_target": 1}


def test_controller_refuses_limits_that_leave_no_room(contract: Contract) -> None:
    _, params = case("case1")
    node = ControllerNode(params, contract)
    node.on_message(contract.encoder("ETC_Target").encode({"TargetAngle": 0.4}))
    node.on_message(contract.encoder("ETC_Limits").encode(
        {"EnvelopeLow": 0.4, "EnvelopeHigh": 0.4, "BoundLow": 0.0, "BoundHigh": 0.4}))  # fmt: skip
    reply = node.on_message(contract.encoder("ETC_Status").encode({"ThrottleAngle": 0.1}))[-1]
    assert contract.message(COMMAND).decode(bytes(reply.data), decode_choices=False)["Enable"] == 0
    assert node.counters.safe_commands == {"limits_leave_no_room": 1}


def test_realtime_options_are_applied_and_reported(contract: Contract) -> None:
    from emulator.clocks import RealTimeOptions

    scenario, params = case("case1")
    scenario = replace(scenario, duration_s=0.2)
    run = run_virtual(scenario, params, contract, "realtime", realtime=RealTimeOptions(rt_priority=10, busy_wait=True))
    stats = run.emulator.clock.summary()
    assert stats["busy_wait"] is True and stats["periods"] == 200
    assert stats["rt_priority"] == "SCHED_FIFO 10" or stats["rt_priority"].startswith("denied")
    import os

    assert os.sched_getscheduler(0) == os.SCHED_OTHER  # restored after the run


def test_a_backlog_of_statuses_is_answered_once_with_the_newest(contract: Contract) -> None:
    _, params = case("case1")
    node = ControllerNode(params, contract)
    target, limits, status = (contract.encoder(n) for n in ("ETC_Target", "ETC_Limits", "ETC_Status"))
    batch = [
        limits.encode({"EnvelopeLow": 0.4, "EnvelopeHigh": 0.4, "BoundLow": 0.0, "BoundHigh": 0.5}),
        target.encode({"TargetAngle": 0.4}),
        status.encode({"ThrottleAngle": 0.10}),
        target.encode({"TargetAngle": 0.4}),
        status.encode({"ThrottleAngle": 0.35}),
    ]
    replies = node.on_batch(batch)
    assert [r.arbitration_id for r in replies] == [0x130, 0x0F0]  # one diag, one command
    diag = contract.message("ETC_ControllerDiag").decode(bytes(replies[0].data))
    assert diag["TrackingError"] == pytest.approx(-0.05, abs=1e-4)  # computed on the newest status
    assert node.counters.skipped_statuses == 1 and node.counters.statuses == 1
