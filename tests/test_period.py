"""One period integrator (``emulator.model.period``): the same results as before it, on every path.

* The angle and the rate of every scenario, offline and in lock-step, equal the digests
  recorded before the node, ``simulate`` and ``resim`` shared the integrator
  (``tests/data/trace_digests.json``, made by ``tests/trace_digests.py``).
* The node gives the same trace with the compiled integrator as with the pure-Python one.
* The command rule equals an oracle written another way (hypothesis).
* A trace row and the next status agree: the row's voltages and timeout flag are its
  period's last sub-step's, which is what ETC_Status and ETC_Sensors report next.
"""

from __future__ import annotations

import functools
import json
import math
from pathlib import Path

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import emulator.node
from dbc.contract import COMMAND, SENSORS, STATUS, Contract
from dbc.messages import parse_sensors, parse_status
from emulator.model.period import PeriodIntegrator, arrival_substep, period_requests, period_switches
from emulator.model.plant import motor_current_a
from emulator.node import EmulatorNode
from emulator.runner import channel_free, open_log_writer
from emulator.scenario import load_scenario
from hil.rig.closed_loop import run_virtual
from tests.conftest import ROOT, SCENARIOS, case
from tests.trace_digests import DIGESTED, UNCHANGED, digests, scenario_files

RECORDED = json.loads((ROOT / "tests" / "data" / "trace_digests.json").read_text())
#: Where a row's u_request/u_applied changed meaning on purpose (first sub-step -> last): a
#: command timeout that begins inside a period (the status outages of these fault scenarios).
CHANGED_ON_PURPOSE = {
    ("scenarios/faults/status_counter_freeze.yaml", "lockstep"),
    ("scenarios/faults/status_silence.yaml", "lockstep"),
}


def test_every_scenario_was_recorded() -> None:
    assert sorted(RECORDED) == [str(path.relative_to(ROOT)) for path in scenario_files()]


@pytest.mark.parametrize("path", scenario_files(), ids=lambda p: str(p.relative_to(SCENARIOS)))
def test_angle_and_rate_are_those_recorded_before_the_shared_integrator(path: Path) -> None:
    name = str(path.relative_to(ROOT))
    now = digests(path)
    for kind, columns in RECORDED[name].items():
        for column in UNCHANGED:
            assert now[kind][column] == columns[column], f"{name} {kind}: {column} changed"
        voltages = [c for c in DIGESTED if c not in UNCHANGED]
        same = [now[kind][c] == columns[c] for c in voltages]
        if (name, kind) in CHANGED_ON_PURPOSE:
            assert not all(same), f"{name} {kind}: expected the voltage columns to change meaning here"
        else:
            assert all(same), f"{name} {kind}: {voltages} changed"


@pytest.mark.parametrize("path", scenario_files(), ids=lambda p: str(p.relative_to(SCENARIOS)))
def test_the_node_gives_the_same_trace_with_either_integrator(
    path: Path, contract: Contract, monkeypatch: pytest.MonkeyPatch
) -> None:
    from controller.params import load_controller_params

    scenario, params = load_scenario(path, duration_s=0.6), load_controller_params(path)
    fast = run_virtual(scenario, params, contract, "lockstep").emulator.trace.data
    monkeypatch.setattr(emulator.node, "PeriodIntegrator", functools.partial(PeriodIntegrator, reference=True))
    slow = run_virtual(scenario, params, contract, "lockstep").emulator.trace.data
    assert fast.shape == slow.shape and np.array_equal(fast.view(np.uint64), slow.view(np.uint64))


def test_the_node_uses_the_compiled_integrator_by_default(contract: Contract) -> None:
    scenario, _ = case("case1")
    node = EmulatorNode(scenario, contract, lambda m: None)
    assert node.integrator.engine == "compiled", node.integrator.engine_note


def test_the_bus_log_marks_received_frames_r_and_sent_ones_t(tmp_path: Path, contract: Contract) -> None:
    """A command from the ECU is logged `` R`` even when the bus says it was not received, as
    SocketCAN does for every frame made on the local host (an ECU on vcan0)."""
    scenario = load_scenario(SCENARIOS / "case1.yaml", duration_s=0.003)
    writer = open_log_writer(tmp_path / "bus.log", "vcan0")
    node = EmulatorNode(scenario, contract, lambda m: None, listeners=[channel_free(writer.on_message_received)])
    command = contract.encoder(COMMAND)
    while not node.finished:
        node.publish()
        frame = command.encode({"Enable": 1, "VoltageRequest": 1.0})
        frame.is_rx = False  # python-can's socketcan: MSG_DONTROUTE, "created on the local host"
        assert node.handle(frame, 0.0)
        node.advance()
    node.finish()
    writer.stop()
    lines = (tmp_path / "bus.log").read_text().splitlines()
    command_id = f" {contract.message(COMMAND).frame_id:03X}#"
    assert {line[-2:] for line in lines if command_id in line} == {" R"}
    assert {line[-2:] for line in lines if command_id not in line} == {" T"}
    assert sum(command_id in line for line in lines) == scenario.ticks


# -- the command rule ------------------------------------------------------------------------


def _oracle(switches: list[tuple[int, float]], voltage: float, last_valid: int | None, first: int, n: int, limit: int):
    """The rule as arrays: the voltage and validity in force at each sub-step, from the latest switch before it."""
    subs = np.arange(n)
    in_force = np.full(n, voltage)
    valid_at = np.full(n, -1 if last_valid is None else last_valid, dtype=np.int64)
    for sub, volts in switches:  # in order: a later switch of the same sub-step overwrites
        if sub < n:
            in_force[subs >= sub] = volts
            valid_at[subs >= sub] = first + sub
    since = first + subs - np.where(valid_at < 0, 0, valid_at)
    held = since > limit
    late = [volts for sub, volts in switches if sub >= n]
    after_v = late[-1] if late else float(in_force[-1])
    after_valid = first + n if late else (None if valid_at[-1] < 0 else int(valid_at[-1]))
    return np.where(held, 0.0, in_force), held, after_v, after_valid


@settings(max_examples=400, deadline=None)
@given(
    raw=st.lists(st.tuples(st.integers(0, 14), st.floats(-20, 20)), max_size=6),
    voltage=st.floats(-20, 20),
    last_valid=st.none() | st.integers(0, 60),
    period=st.integers(0, 8),
    limit=st.integers(0, 40),
)
def test_the_command_rule_equals_an_oracle(
    raw: list[tuple[int, float]], voltage: float, last_valid: int | None, period: int, limit: int
) -> None:
    n = 10
    first = period * n
    if last_valid is not None:
        last_valid = min(last_valid, first)  # a command of the past
    switches = sorted(raw, key=lambda s: s[0])
    asked = period_requests(switches, voltage, last_valid, first_substep=first, substeps=n, timeout_substeps=limit)
    want_request, want_held, want_v, want_valid = _oracle(switches, voltage, last_valid, first, n, limit)
    assert asked.request_v == want_request.tolist() and asked.timed_out == want_held.tolist()
    assert (asked.voltage_v, asked.last_valid_substep) == (want_v, want_valid)


def test_a_command_takes_over_at_the_first_substep_starting_at_or_after_its_arrival() -> None:
    h = 0.04 / 40  # the VM scenarios' grid: 1 ms sub-steps of a 25 Hz period
    assert [arrival_substep(offset, h) for offset in (0.0, 0.5 * h, 3 * h, 0.04)] == [0, 1, 3, 40]
    assert arrival_substep(0.1 * 3 / 100, 0.1 / 100) == 3  # 3 h computed with a rounding error above it
    # the later of two in one sub-step stays after it (and wins), whatever their order in time
    assert period_switches([(2.5 * h, 1.0), (0.0, 2.0), (2.2 * h, 3.0)], h) == [(0, 2.0), (3, 1.0), (3, 3.0)]
    # one command (a lock-step period's), a list or any iterable: the same switch
    assert period_switches([(2.2 * h, 3.0)], h) == period_switches(iter([(2.2 * h, 3.0)]), h) == [(3, 3.0)]
    assert period_switches([], h) == []


# -- a row and the next status agree -------------------------------------------------------------


@pytest.mark.parametrize("name", ["case1", "realistic/case1"])
def test_a_row_carries_what_the_next_status_reports(contract: Contract, name: str) -> None:
    """Commands part-way through periods (as in real time), some periods without one (timeouts)."""
    scenario = load_scenario(SCENARIOS / f"{name}.yaml", duration_s=0.3)
    sent: list[can.Message] = []
    node = EmulatorNode(scenario, contract, sent.append)
    command = contract.encoder(COMMAND)
    decode = {name: contract.message(name) for name in (STATUS, SENSORS)}
    rng = np.random.default_rng(7)
    period = scenario.control_period_s
    timeout_periods = math.ceil(scenario.command_timeout_s / period)
    silent = range(100, 100 + timeout_periods + 5)  # long enough for the timeout to begin mid-period
    statuses, sensors = [], []
    while not node.finished:
        node.publish()
        if node.tick not in silent:
            volts = float(rng.uniform(-14.0, 14.0))  # past the realistic supply: saturation too
            node.handle(command.encode({"Enable": 1, "VoltageRequest": volts}), float(rng.uniform(0, period)))
        node.advance()
    node.finish()
    for frame in sent:
        if frame.arbitration_id == decode[STATUS].frame_id:
            statuses.append(parse_status(decode[STATUS].decode(bytes(frame.data))))
        elif frame.arbitration_id == decode[SENSORS].frame_id:
            sensors.append(parse_sensors(decode[SENSORS].decode(bytes(frame.data))))
    trace = node.recorder.trace()
    rows = len(trace)
    assert len(statuses) == rows and len(sensors) == rows
    lsb = contract.message(STATUS).get_signal_by_name("AppliedVoltage").scale
    reported = np.array([s.applied_voltage_v for s in statuses[1:]])
    assert np.all(np.abs(reported - trace["u_applied"][:-1]) <= lsb / 2 + 1e-12)
    flags = np.array([s.command_timeout for s in statuses[1:]])
    assert np.array_equal(flags, trace["command_timeout"][:-1] > 0)
    assert flags.any() and not flags.all()
    # a timeout that began inside a period: that row's flag is set, and it shows 0 V
    assert np.all(trace["u_applied"][trace["command_timeout"] > 0] == 0.0)
    params = scenario.plant_model().params
    current = [motor_current_a(trace["u_applied"][k], trace["omega"][k + 1], params) for k in range(rows - 1)]
    signal = contract.message(SENSORS).get_signal_by_name("MotorCurrent")
    measured = np.array([s.motor_current_a for s in sensors[1:]])
    expected = np.clip(current, signal.minimum, signal.maximum)
    assert np.all(np.abs(measured - expected) <= signal.scale / 2 + 1e-9)
