"""Fault injection: the specs and their rules, the pure transforms, and each fault scenario end to end."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.params import load_controller_params
from dbc.contract import COMMAND, FAULT_STATUS, RIG_FAULT_COMMAND, SENSORS, STATUS, TARGET, Contract
from emulator.faults import (
    KINDS,
    TARGET_BY_CODE,
    BusFaultState,
    CounterField,
    FaultInjector,
    FaultSpec,
    RigControl,
    Trigger,
    active_mask,
    bus_fault,
    faulty_model,
    faulty_tps,
    is_active,
    release,
)
from emulator.model.params import SensorConfig
from emulator.model.sensors import TpsReading, angle_from_tps, tps_adc, tps_analog
from emulator.node import PLANT_TIME_EPOCH_S, EmulatorNode
from emulator.scenario import Scenario, load_scenario, scenario_from_mapping
from etcs_common.config import ConfigError, read_yaml
from hil.logs.trace import trace_from_log
from hil.results.outputs import build_report
from hil.rig.closed_loop import RunResult, run_virtual
from tests.conftest import SCENARIOS

FAULTS = SCENARIOS / "faults"
BASE = SCENARIOS / "realistic" / "case1.yaml"
PERIOD = 0.001
SENSOR = SensorConfig()
#: One ADC step of the default 12-bit TPS input, in radians of plate angle.
TPS_LSB_RAD = 5.0 / 4095 / (4.0 / (math.pi / 2))


def spec(**kw: Any) -> FaultSpec:
    return FaultSpec(**kw)


def bit(kind: str) -> int:
    return active_mask([kind])


def with_faults(*faults: dict[str, Any], **top: Any) -> Scenario:
    """realistic/case1 with these faults, built (and checked) as a scenario file would be."""
    return scenario_from_mapping({**read_yaml(BASE), "faults": list(faults), **top}, source="test.yaml")


# -- the specs and their rules -----------------------------------------------------------------
def test_the_dbc_value_tables_are_the_code_tables(contract: Contract) -> None:
    command = contract.message(RIG_FAULT_COMMAND)
    kinds = {int(k): str(v) for k, v in (command.get_signal_by_name("FaultKind").choices or {}).items()}
    assert kinds == {0: "none", **{info.code: kind for kind, info in KINDS.items()}}
    targets = {int(k): str(v) for k, v in (command.get_signal_by_name("FaultTarget").choices or {}).items()}
    assert {k: v.lower() if k < 3 else v for k, v in targets.items()} == {**TARGET_BY_CODE, 0: "none"}
    # Every kind has a bit of its own in the status (and in the trace's faults_active).
    mask = contract.message(FAULT_STATUS).get_signal_by_name("ActiveFaults")
    assert active_mask(KINDS) == mask.maximum and len({bit(k) for k in KINDS}) == len(KINDS)


@pytest.mark.parametrize(
    ("fault", "key", "says"),
    [
        ({"kind": "tps_meltdown", "target": "tps1"}, "faults[0].kind", "expected one of"),
        ({"kind": "tps_offset", "target": "tps1"}, "faults[0].offset_v", "required"),
        ({"kind": "tps_offset", "target": "tps3", "offset_v": 0.1}, "faults[0].target", "'tps1', 'tps2'"),
        ({"kind": "tps_offset", "target": "tps1", "offset_v": 0.1, "friction_nm": 1}, "faults[0].friction_nm",
         "not a parameter"),
        ({"kind": "hbridge_disabled", "target": "ETC_Status"}, "faults[0].target", "takes no target"),
        ({"kind": "bus_drop", "target": "ETC_Command"}, "faults[0].target", "'ETC_Status'"),
        ({"kind": "bus_drop", "target": "ETC_Status", "probability": 1.5}, "faults[0].probability", "(0, 1]"),
        ({"kind": "supply_sag", "supply_voltage_v": -1}, "faults[0].supply_voltage_v", "[0, 60] V"),
        ({"kind": "plate_stuck", "trigger": {"angle_above_rad": 0.3, "angle_below_rad": 0.1}}, "faults[0].trigger",
         "exactly one"),
        ({"kind": "plate_stuck", "angle_rad": 2.0}, "faults[0].angle_rad", "between the end stops"),
        ({"kind": "hbridge_disabled", "start_s": 5.0}, "faults[0].start_s", "before the end of the run"),
        ({"kind": "counter_skip", "target": "ETC_Status", "skip": 15}, "faults[0].skip", "[1, 14]"),
    ],
)  # fmt: skip
def test_a_bad_fault_names_the_file_the_key_and_the_rule(fault: dict[str, Any], key: str, says: str) -> None:
    with pytest.raises(ConfigError) as err:
        with_faults(fault)
    assert any(p.startswith(f"test.yaml: key '{key}'") and says in p for p in err.value.problems), err.value.problems


def test_faults_and_rig_control_default_to_none() -> None:
    scenario = load_scenario(BASE)
    assert scenario.faults == () and scenario.rig_control == RigControl(accept_fault_commands=False)


@settings(max_examples=300, deadline=None)
@given(
    start=st.floats(0, 10),
    duration=st.floats(1e-3, 10),
    t=st.floats(0, 25),
)
def test_a_fault_window_is_exactly_start_to_start_plus_duration(start: float, duration: float, t: float) -> None:
    fault = spec(kind="hbridge_disabled", start_s=start, duration_s=duration)
    if min(abs(t - start), abs(t - start - duration)) > 1e-8:  # the edges themselves: up to float rounding
        assert is_active(fault, start, t) == (start <= t < start + duration)
    assert is_active(fault, start, start) and not is_active(fault, start, start + duration)
    assert not is_active(fault, None, t)  # not started (a trigger that never held)
    assert is_active(replace(fault, duration_s=None), start, t) == (t >= start - 1e-9)


@settings(max_examples=30, deadline=None)
@given(start_ticks=st.integers(0, 50), duration_ticks=st.integers(1, 50))
def test_in_a_run_a_fault_is_in_force_for_exactly_its_periods(start_ticks: int, duration_ticks: int) -> None:
    scenario = with_faults({"kind": "hbridge_disabled", "start_s": start_ticks * PERIOD,
                            "duration_s": duration_ticks * PERIOD}, duration_s=0.12)  # fmt: skip
    node = EmulatorNode(scenario, _contract(), lambda m: None)
    for _ in range(scenario.ticks):
        node.publish()
        node.advance()
    active = np.nonzero(node.recorder.trace()["faults_active"])[0]
    assert active.tolist() == list(range(start_ticks, min(start_ticks + duration_ticks, scenario.ticks + 1)))


# -- the pure transforms ---------------------------------------------------------------------------
@settings(max_examples=100, deadline=None)
@given(theta=st.floats(-0.2, 1.8), volts=st.floats(-30, 30), omega=st.floats(-50, 50))
def test_with_no_fault_in_force_the_transforms_are_the_identity(theta: float, volts: float, omega: float) -> None:
    analog = tps_analog(theta, SENSOR)
    assert faulty_tps(analog, [], SENSOR) == analog
    model = load_scenario(BASE).plant_model()
    assert faulty_model(model, []) is model
    frames = [_contract().encoder(STATUS).encode({"ThrottleAngle": theta, "AngularRate": omega})]
    injector = FaultInjector([], seed=1, rig_control=RigControl(), counters={})
    injector.update(0.0, theta, SENSOR)
    assert injector.frames(STATUS, frames, 0) is frames and injector.bridge_voltage(volts) == volts
    assert injector.model(model) is model and injector.stuck_angle_rad is None and injector.mask == 0


@pytest.mark.parametrize(
    ("fault", "track", "expected"),
    [
        ({"kind": "tps_offset", "offset_v": 0.2}, "tps1", lambda healthy: healthy + 0.2),
        ({"kind": "tps_open_circuit"}, "tps2", lambda healthy: 0.0),
        ({"kind": "tps_short_to_supply"}, "tps1", lambda healthy: 5.0),
        ({"kind": "tps_stuck", "voltage_v": 1.25}, "tps2", lambda healthy: 1.25),
        ({"kind": "tps_disagreement", "angle_error_rad": 0.1}, "tps2",
         lambda healthy: healthy - 0.1 * 4 / (math.pi / 2)),
    ],
)  # fmt: skip
def test_sensor_faults_act_on_their_track_only(fault: dict[str, Any], track: str, expected: Any) -> None:
    theta = 0.4
    healthy = tps_analog(theta, SENSOR)
    index = ("tps1", "tps2").index(track)
    injector = FaultInjector([spec(target=track, **fault)], seed=0, rig_control=RigControl(), counters={})
    injector.update(0.0, theta, SENSOR)
    faulty = injector.sensors(healthy, 0.0, SENSOR)
    assert faulty[index] == pytest.approx(expected(healthy[index]), abs=1e-12)
    assert faulty[1 - index] == healthy[1 - index]
    assert injector.mask == bit(fault["kind"])


def test_a_stuck_sensor_keeps_its_value_and_a_drift_grows_linearly() -> None:
    stuck = spec(kind="tps_stuck", target="tps1", start_s=0.01)
    drift = spec(kind="tps_drift", target="tps2", start_s=0.01, drift_v_per_s=2.0)
    injector = FaultInjector([stuck, drift], seed=0, rig_control=RigControl(), counters={})
    readings = []
    for tick, theta in enumerate((0.1, 0.2, 0.3, 0.4)):
        t = 0.01 * tick
        injector.update(t, theta, SENSOR)
        readings.append(injector.sensors(tps_analog(theta, SENSOR), t, SENSOR))
    assert readings[0] == tps_analog(0.1, SENSOR)  # before the window
    assert readings[1].tps1_v == readings[2].tps1_v == readings[3].tps1_v == tps_analog(0.2, SENSOR).tps1_v
    for tick in (1, 2, 3):
        elapsed = 0.01 * tick - 0.01
        assert readings[tick].tps2_v == pytest.approx(tps_analog(0.1 * (tick + 1), SENSOR).tps2_v + 2.0 * elapsed)


def test_extra_noise_is_seeded_and_has_its_rms() -> None:
    def samples(seed: int) -> np.ndarray:
        noise = spec(kind="tps_noise", target="tps1", noise_v_rms=0.05)
        injector = FaultInjector([noise], seed=seed, rig_control=RigControl(), counters={})
        injector.update(0.0, 0.4, SENSOR)
        clean = tps_analog(0.4, SENSOR)
        return np.array([injector.sensors(clean, 0.0, SENSOR).tps1_v - clean.tps1_v for _ in range(4000)])

    first, again, other = samples(7), samples(7), samples(8)
    assert np.array_equal(first, again) and not np.array_equal(first, other)
    assert float(np.std(first)) == pytest.approx(0.05, rel=0.05) and abs(float(np.mean(first))) < 0.005


def test_actuator_faults_change_parameters_not_equations() -> None:
    model = load_scenario(BASE).plant_model()
    open_load = faulty_model(model, [spec(kind="motor_open_load")])
    assert open_load.params.torque_per_volt("realistic") == 0.0  # no torque ...
    assert open_load.params.damping_nm_s_per_rad() < model.params.damping_nm_s_per_rad()  # ... and no EMF braking
    sag = faulty_model(model, [spec(kind="supply_sag", supply_voltage_v=6.0)])
    assert sag.realism.supply_voltage_v == 6.0 and sag.realism.supply_saturation
    both = faulty_model(model, [spec(kind="extra_friction", friction_nm=0.01), spec(kind="disturbance_torque",
                                                                                    torque_nm=0.05)])  # fmt: skip
    assert both.params.friction_coulomb_nm == pytest.approx(model.params.friction_coulomb_nm + 0.01)
    assert both.params.airflow_torque_nm == pytest.approx(model.params.airflow_torque_nm + 0.05)
    assert model.params.friction_coulomb_nm == 0.0048  # the original is untouched (frozen, replaced)


def _status_frames(contract: Contract, n: int) -> list[can.Message]:
    encoder = contract.encoder(STATUS)
    return [encoder.encode({"ThrottleAngle": 0.001 * i}) for i in range(n)]


def _through(
    fault: FaultSpec, frames: list[can.Message], contract: Contract, *, ticks_after: int = 0
) -> list[can.Message]:
    """One frame per period through a bus fault in force, then ``ticks_after`` periods with it ended."""
    counter = CounterField.of(contract.message(STATUS))
    state, out, rng = BusFaultState(), [], np.random.default_rng(0)
    for tick, frame in enumerate(frames):
        sent, state = bus_fault(fault, state, [frame], tick, counter, rng)
        out += sent
    released, state = release(state)
    return out + released if ticks_after else out


@pytest.mark.parametrize(
    ("kind", "extra", "rejected", "lost"),
    [
        ("counter_freeze", {}, {f"{STATUS}:stale_counter": 9}, 0),
        ("counter_skip", {"skip": 2}, {}, 18),
        ("crc_corrupt", {}, {f"{STATUS}:crc": 10}, 0),
        ("bus_duplicate", {}, {f"{STATUS}:stale_counter": 10}, 0),
    ],
)
def test_bus_faults_are_what_a_real_receiver_sees(
    kind: str, extra: dict[str, Any], rejected: dict[str, int], lost: int, contract: Contract
) -> None:
    out = _through(spec(kind=kind, target=STATUS, **extra), _status_frames(contract, 10), contract)
    receiver = contract.receiver([STATUS])
    for frame in out:
        receiver.receive(frame)
    assert receiver.stats.rejected == rejected and receiver.stats.lost_frames == lost


def test_drop_delay_and_reorder(contract: Contract) -> None:
    frames = _status_frames(contract, 10)
    assert _through(spec(kind="bus_drop", target=STATUS), frames, contract) == []
    half = _through(spec(kind="bus_drop", target=STATUS, probability=0.5), frames * 40, contract)
    assert 150 < len(half) < 250 and half == _through(spec(kind="bus_drop", target=STATUS, probability=0.5),
                                                      frames * 40, contract)  # fmt: skip
    counter = CounterField.of(contract.message(STATUS))
    state, timeline = BusFaultState(), []
    for tick, frame in enumerate(frames):
        delay = spec(kind="bus_delay", target=STATUS, periods=3)
        sent, state = bus_fault(delay, state, [frame], tick, counter, np.random.default_rng(0))
        timeline.append(sent)
    assert timeline[:3] == [[], [], []] and all(timeline[t] == [frames[t - 3]] for t in range(3, 10))
    assert release(state)[0] == frames[7:]  # the end of the fault lets the held frames go, in order
    swapped = _through(spec(kind="bus_reorder", target=STATUS), frames, contract)
    assert swapped == [frames[1], frames[0], frames[3], frames[2], frames[5], frames[4], frames[7], frames[6],
                       frames[9], frames[8]]  # fmt: skip


# -- the node: no fault, repeatability, rig commands -----------------------------------------------
def _contract() -> Contract:
    from dbc.contract import load_contract

    return load_contract()


def _frames_by_id(path: Path) -> dict[int, list[tuple[float, bytes]]]:
    out: dict[int, list[tuple[float, bytes]]] = {}
    for msg in can.LogReader(str(path)):
        out.setdefault(msg.arbitration_id, []).append((round(msg.timestamp, 9), bytes(msg.data)))
    return out


def test_a_fault_that_never_starts_changes_no_frame_and_no_number(contract: Contract, tmp_path: Path) -> None:
    """The fault path with nothing in force is the no-fault path: same frames of every existing ID, same trace."""
    plain = load_scenario(BASE)
    inert = with_faults({"kind": "plate_stuck", "trigger": {"angle_above_rad": 2.5}},
                        {"kind": "bus_drop", "target": STATUS, "trigger": {"angle_below_rad": -0.5}})  # fmt: skip
    params = load_controller_params(BASE)
    runs = [run_virtual(s, params, contract, "lockstep", log_path=tmp_path / f"{i}.log") for i, s in
            enumerate((plain, inert))]  # fmt: skip
    assert np.array_equal(runs[0].emulator.trace.data, runs[1].emulator.trace.data, equal_nan=True)
    logs = [_frames_by_id(tmp_path / f"{i}.log") for i in range(2)]
    fault_status = contract.message(FAULT_STATUS).frame_id
    assert {k: v for k, v in logs[0].items() if k != fault_status} == {
        k: v for k, v in logs[1].items() if k != fault_status
    }
    assert [e.start_s for e in runs[1].emulator.faults] == [None, None]


def test_lockstep_runs_with_random_faults_are_bit_for_bit_repeatable(contract: Contract, tmp_path: Path) -> None:
    scenario = with_faults(
        {"kind": "tps_noise", "target": "tps1", "noise_v_rms": 0.02, "start_s": 0.1, "duration_s": 0.1},
        {"kind": "bus_drop", "target": SENSORS, "probability": 0.3, "start_s": 0.1, "duration_s": 0.2},
        {"kind": "bus_drop", "target": TARGET, "probability": 0.3, "start_s": 0.2, "duration_s": 0.1},
        duration_s=0.4,
    )
    params = load_controller_params(BASE)
    for i in range(2):
        run = run_virtual(scenario, params, contract, "lockstep", log_path=tmp_path / f"bus{i}.log")
        run.emulator.trace.write_csv(tmp_path / f"trace{i}.csv")
    assert (tmp_path / "trace0.csv").read_bytes() == (tmp_path / "trace1.csv").read_bytes()
    assert (tmp_path / "bus0.log").read_bytes() == (tmp_path / "bus1.log").read_bytes()
    dropped = run.emulator.faults[1].frames
    assert dropped is not None and 30 < dropped["dropped"] < 90  # of 200 frames at 0.3


def _drive(
    scenario: Scenario, contract: Contract, commands: dict[int, list[can.Message]], ticks: int
) -> tuple[EmulatorNode, list[can.Message]]:
    """The node on a real virtual bus, a tester on the same bus sending ``commands[tick]`` after that tick's status."""
    channel = f"rig-{id(commands)}"
    emu_bus = can.Bus(interface="virtual", channel=channel, ignore_config=True)
    tester = can.Bus(interface="virtual", channel=channel, ignore_config=True)
    ecu = contract.encoder(COMMAND)
    seen: list[can.Message] = []
    try:
        node = EmulatorNode(scenario, contract, emu_bus.send, plant_timestamps=True)
        for tick in range(ticks):
            node.publish()
            for frame in [*commands.get(tick, []), ecu.encode({"Enable": 1, "VoltageRequest": 1.4})]:
                tester.send(frame)
            while (msg := emu_bus.recv(0.0)) is not None:
                node.handle(msg)
            node.advance()
        while (msg := tester.recv(0.0)) is not None:
            seen.append(msg)
    finally:
        emu_bus.shutdown()
        tester.shutdown()
    return node, seen


def test_rig_commands_switch_faults_at_run_time_when_enabled(contract: Contract) -> None:
    tester = contract.encoder(RIG_FAULT_COMMAND)
    code = KINDS["hbridge_disabled"].code
    on, off = tester.encode({"Activate": 1, "FaultKind": code}), tester.encode({"Activate": 0, "FaultKind": code})
    bad = tester.encode({"Activate": 1, "FaultKind": KINDS["tps_offset"].code, "FaultTarget": 1})  # no offset given
    scenario = replace(load_scenario(FAULTS / "rig_control.yaml"), duration_s=0.05)
    node, seen = _drive(scenario, contract, {9: [on], 19: [off], 29: [bad]}, 40)
    trace = node.recorder.trace()
    # In force from the period after the one it came in, until the period after the 'off'.
    assert np.nonzero(trace["faults_active"])[0].tolist() == list(range(10, 20))
    assert np.all(trace["u_applied"][10:20] == 0.0) and np.allclose(trace["u_applied"][20:40], 1.4, atol=1e-9)
    assert node.faults.rig_commands == {"applied": 2, "ignored": 0, "refused": 1}
    assert "offset_v" in node.faults.refusals[0]
    (entry,) = node.faults.log()
    assert (entry.kind, entry.source, entry.start_s, entry.end_s) == ("hbridge_disabled", "bus", 0.01, 0.02)
    status = contract.message(FAULT_STATUS)
    reports = [_decode(status, m) for m in seen if m.arbitration_id == status.frame_id]
    assert {r["ActiveFaults"] for r in reports} == {0, bit("hbridge_disabled")}
    assert reports[-1]["LastRigCommand"] == 3 and reports[-1]["RigControl"] == 1


def test_rig_commands_are_ignored_and_counted_unless_enabled(contract: Contract) -> None:
    on = contract.encoder(RIG_FAULT_COMMAND).encode({"Activate": 1, "FaultKind": KINDS["hbridge_disabled"].code})
    node, _ = _drive(replace(load_scenario(BASE), duration_s=0.02), contract, {3: [on], 4: [on]}, 10)
    # The repeat of the same frame is stale: rejected by the receiver, never reaching the rig logic.
    assert node.faults.rig_commands == {"applied": 0, "ignored": 1, "refused": 0}
    assert node.receiver.stats.rejected == {f"{RIG_FAULT_COMMAND}:stale_counter": 1}
    assert not node.recorder.trace()["faults_active"].any() and node.faults.log() == ()


# -- the fault scenarios, end to end over the bus with the project's controller -----------------------
def _run(name: str, tmp_path: Path) -> tuple[Scenario, RunResult, dict[int, list[dict[str, float]]]]:
    path = FAULTS / f"{name}.yaml"
    scenario = load_scenario(path)
    contract = _contract()
    log = tmp_path / "bus.log"
    run = run_virtual(scenario, load_controller_params(path), contract, "lockstep", log_path=log)
    assert run.emulator.completed
    decoded: dict[int, list[dict[str, float]]] = {}
    for msg in can.LogReader(str(log)):
        try:
            message = contract.database.get_message_by_frame_id(msg.arbitration_id)
        except KeyError:
            continue
        t = round(msg.timestamp - PLANT_TIME_EPOCH_S, 6)  # a lock-step log: plant time, to the microsecond
        decoded.setdefault(msg.arbitration_id, []).append({"t": t, **_decode(message, msg)})
    return scenario, run, decoded


def _decode(message: Any, msg: can.Message) -> dict[str, float]:
    return dict(message.decode(bytes(msg.data), decode_choices=False))


def _rows(trace: Any, column: str) -> list[int]:
    return np.nonzero(trace[column] > 0)[0].tolist()


def _report_faults(scenario: Scenario, run: RunResult) -> list[dict[str, Any]]:
    report = build_report(run.emulator.trace, scenario, mode="run", law="ablf", completed=True,
                          faults=run.emulator.faults, extra={"bus": run.emulator.summary()})  # fmt: skip
    assert "faults" not in report["bus"]
    return report["faults"]


def test_status_silence_times_out_to_limp_home_and_recovers(tmp_path: Path) -> None:
    scenario, run, frames = _run("status_silence", tmp_path)
    trace = run.emulator.trace
    assert _rows(trace, "faults_active") == list(range(300, 450))
    assert not [f for f in frames[0x110] if 0.3 <= f["t"] < 0.45]  # no status on the bus in the outage
    # The last command answered the status of period 299: 20 ms later (the timeout) 0 V and the flag.
    timeout = _rows(trace, "command_timeout")
    assert timeout[0] == 299 + round(scenario.command_timeout_s / PERIOD)
    assert timeout == list(range(timeout[0], 450))  # cleared in the period the first status is answered
    assert np.all(trace["u_applied"][timeout[0] + 1 : 450] == 0.0)
    assert trace["theta"][449] < 0.06  # the spring took it down to limp-home (0.0349) and below
    assert _report_faults(scenario, run) == [{
        "kind": "stop_publishing", "target": STATUS, "source": "scenario", "start_s": 0.3, "end_s": 0.45,
        "parameters": {}, "trigger": None, "frames": {"not_sent": 150},
    }]  # fmt: skip
    assert abs(trace["theta"][-1] - 0.4) < 0.008  # back at the target
    assert frames[0x110][-1]["CommandTimeout"] == 0


def test_status_counter_freeze_is_rejected_by_the_ecu(tmp_path: Path) -> None:
    _, run, frames = _run("status_counter_freeze", tmp_path)
    trace = run.emulator.trace
    assert _rows(trace, "faults_active") == list(range(300, 400))
    frozen = {f["Counter"] for f in frames[0x110] if 0.3 <= f["t"] < 0.4}
    assert len(frozen) == 1  # one counter value for 100 frames
    assert run.controller["receive"]["rejected"] == {f"{STATUS}:stale_counter": 99}
    timeout = _rows(trace, "command_timeout")
    assert 300 < timeout[0] <= 300 + 20 and timeout[-1] < 402  # within the timeout, cleared on the next fresh status
    assert run.emulator.faults[0].frames == {"counter_frozen": 99}
    assert trace["theta"][399] < 0.3 and abs(trace["theta"][-1] - 0.4) < 0.008


def test_tps_disagreement_is_on_the_bus_and_the_ecu_goes_safe(tmp_path: Path) -> None:
    scenario, run, frames = _run("tps_disagreement", tmp_path)
    trace = run.emulator.trace
    assert _rows(trace, "faults_active") == list(range(300, 500))
    assert set(trace["faults_active"][300:500]) == {bit("tps_disagreement")} == {64}
    config = scenario.plant.realism.sensors
    for row, sensors in enumerate(frames[0x111]):
        angle1 = angle_from_tps(TpsReading(sensors["Tps1Voltage"], config.reference_v - sensors["Tps1Voltage"]), config)
        angle2 = angle_from_tps(TpsReading(config.reference_v - sensors["Tps2Voltage"], sensors["Tps2Voltage"]), config)
        expected = 0.1 if 0.3 <= sensors["t"] < 0.5 else 0.0
        assert angle2 - angle1 == pytest.approx(expected, abs=2 * TPS_LSB_RAD), row
        assert angle1 == pytest.approx(trace["theta"][row], abs=TPS_LSB_RAD)  # TPS1 stays right
    status = [f for f in frames[0x101] if 0.3 <= f["t"] < 0.5]
    assert status and all(f["ActiveFaults"] == 64 and f["ActiveCount"] == 1 for f in status)
    # The reference ECU's plausibility check (controller/node.py) answers the first faulty
    # status with its fail-safe: 0 V, Enable = 0, reason in ETC_ControllerDiag.
    assert trace["ecu_fail_safe"][300] > 0 and np.all(trace["u_request"][300:500] == 0.0)
    assert trace["ecu_fail_safe"][520] == 0 and abs(trace["theta"][-1] - 0.4) < 0.008  # recovered
    # The bus log tells the same story: faults and the ECU's reason, row for row.
    from_log = trace_from_log(tmp_path / "bus.log", _contract()).trace
    assert len(from_log) == len(trace)
    for column in ("faults_active", "ecu_fail_safe"):
        assert np.array_equal(from_log[column], trace[column]), column


def test_supply_sag_clips_the_step_and_flags_it(tmp_path: Path) -> None:
    scenario, run, frames = _run("supply_sag", tmp_path)
    trace = run.emulator.trace
    sag = slice(0, 60)
    assert np.max(np.abs(trace["u_applied"][sag])) == 4.0
    clipped = np.nonzero(trace["u_request"][sag] > 4.0)[0]
    assert clipped.size > 10  # the ECU asked for more than the sagged supply
    # SupplySaturated in the status after each clipped period (the status reports the period before it).
    saturated = {round(f["t"] / PERIOD) for f in frames[0x110] if f["SupplySaturated"]}
    assert saturated == {int(k) + 1 for k in clipped}
    assert np.max(np.abs(trace["u_applied"][60:])) <= 12.0 and run.emulator.impacts == 0
    assert np.all((trace["theta"] > trace["bound_low"]) & (trace["theta"] < trace["bound_high"]))
    assert abs(trace["theta"][-1] - 0.4) < 0.008
    assert _report_faults(scenario, run)[0]["parameters"] == {"supply_voltage_v": 4.0}


def test_a_stuck_plate_holds_while_the_motor_pushes(tmp_path: Path) -> None:
    scenario, run, frames = _run("plate_stuck", tmp_path)
    trace = run.emulator.trace
    stuck = _rows(trace, "faults_active")
    first = int(np.argmax(trace["theta"] > 0.3))  # the trigger: the first period with the plate above 0.3 rad
    assert stuck == list(range(first, first + 80))
    assert len(set(trace["theta"][first : first + 81])) == 1  # not a micro-radian of motion
    entry = _report_faults(scenario, run)[0]
    assert entry["start_s"] == pytest.approx(first * PERIOD) and entry["trigger"] == {"angle_above_rad": 0.3}
    assert entry["parameters"]["angle_rad"] == trace["theta"][first]
    # A stalled motor draws (V - 0) / R_a.
    r_a = scenario.plant.params.resistance_ohm
    sensors = {round(f["t"] / PERIOD): f["MotorCurrent"] for f in frames[0x111]}
    for row in range(first + 2, first + 80):
        assert sensors[row] == pytest.approx(trace["u_applied"][row - 1] / r_a, abs=2e-3)
    assert np.all((trace["theta"] > trace["bound_low"]) & (trace["theta"] < trace["bound_high"]))
    assert abs(trace["theta"][-1] - 0.4) < 0.008


def test_hbridge_disabled_applies_nothing_without_a_timeout(tmp_path: Path) -> None:
    _, run, frames = _run("hbridge_disabled", tmp_path)
    trace = run.emulator.trace
    assert _rows(trace, "faults_active") == list(range(300, 450))
    assert np.all(trace["u_applied"][300:450] == 0.0) and trace["u_request"][300:450].max() > 10.0
    assert not trace["command_timeout"].any()
    assert all(f["AppliedVoltage"] == 0 for f in frames[0x110] if 0.301 <= f["t"] < 0.451)
    assert trace["theta"][449] < 0.06 and abs(trace["theta"][-1] - 0.4) < 0.008


def test_every_fault_scenario_loads_and_says_what_it_shows() -> None:
    paths = sorted(FAULTS.glob("*.yaml"))
    assert len(paths) >= 7
    for path in paths:
        text = path.read_text()
        assert text.startswith("# ") and "Expected" not in text, path.name  # the prose became expectations
        scenario = load_scenario(path)
        assert scenario.name.startswith("fault-") and (scenario.faults or scenario.rig_control.accept_fault_commands)
        assert scenario.expect or path.name == "rig_control.yaml", path.name


def test_a_simulation_lists_the_faults_it_does_not_apply() -> None:
    scenario = load_scenario(FAULTS / "hbridge_disabled.yaml")
    report = build_report(_sim_trace(scenario), scenario, mode="simulate", law="ablf", completed=True)
    assert report["faults"] == [{"kind": "hbridge_disabled", "target": None, "applied": False,
                                 "reason": "simulate injects no faults"}]  # fmt: skip


def _sim_trace(scenario: Scenario) -> Any:
    from hil.offline.simulate import simulate

    return simulate(replace(scenario, duration_s=0.01), load_controller_params(FAULTS / "hbridge_disabled.yaml")).trace


def test_sensors_split_into_analog_and_adc_is_the_old_reading() -> None:
    from emulator.model.sensors import tps_voltages

    rng_a, rng_b = np.random.default_rng(3), np.random.default_rng(3)
    noisy = replace(SENSOR, noise_v_rms=0.01)
    for theta in np.linspace(-0.1, 1.7, 50):
        assert tps_voltages(float(theta), noisy, rng_a) == tps_adc(tps_analog(float(theta), noisy, rng_b), noisy)


def test_trigger_fires_on_its_side_only() -> None:
    assert Trigger(angle_above_rad=0.3).fires(0.31) and not Trigger(angle_above_rad=0.3).fires(0.3)
    assert Trigger(angle_below_rad=0.1).fires(0.05) and not Trigger(angle_below_rad=0.1).fires(0.2)
