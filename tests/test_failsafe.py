"""The reference ECU's fail-safe: each reason trips it within a status; latched, reported, recovered by rule.

Frames are made by the contract's encoders and fed to ``ControllerNode.on_batch``; the
sensor voltages come from the emulator's own sensor model, so the ECU's calibration is
checked against the throttle it will meet. The closed-loop tests prove the other side:
no false alarm on any scenario, with sensor noise too.
"""

from __future__ import annotations

import math
import threading
from dataclasses import replace
from pathlib import Path
from typing import Any, cast

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.node import ControllerNode, serve
from controller.params import ControllerParams, FailSafeParams, load_controller_params
from controller.plausibility import REASONS, TpsVoltages, check_status, track_angles
from dbc.contract import COMMAND, CONTROLLER_DIAG, LIMITS, SENSORS, STATUS, TARGET, Contract
from dbc.messages import DIAG_FAIL_SAFE as FAIL_SAFE_SIGNAL
from emulator.model.params import SensorConfig
from emulator.model.sensors import tps_voltages
from emulator.scenario import load_scenario
from etcs_common.signals import Measurement
from hil.logs.trace import trace_from_log
from hil.rig.closed_loop import run_virtual
from tests.conftest import SCENARIOS

FAIL_SAFE = FailSafeParams()
N = FAIL_SAFE.stale_after_periods
M = FAIL_SAFE.recovery_statuses
SENSORS_12BIT = SensorConfig()  # the emulator's default sensors: 12-bit ADC on 5 V, no noise
TARGET_RAD = 0.4


class Rig:
    """Plays the throttle body and the rig towards one ControllerNode, a period at a time."""

    def __init__(self, contract: Contract, params: ControllerParams | None = None) -> None:
        self.contract = contract
        self.node = ControllerNode(params or ControllerParams(), contract)
        self.encoders = {name: contract.encoder(name) for name in (TARGET, LIMITS, SENSORS, STATUS)}

    def frame(self, name: str, **values: float) -> can.Message:
        return self.encoders[name].encode(values)

    def period(
        self,
        angle: float = 0.35,
        *,
        tps: TpsVoltages | None = None,
        status: can.Message | None = None,
        sensors: bool = True,
        send_status: bool = True,
        target: bool = True,
    ) -> list[can.Message]:
        """One period's frames (limits, target, sensors, status); the node's answer."""
        frames = [self.frame(LIMITS, EnvelopeLow=0.4, EnvelopeHigh=0.4, BoundLow=0.0, BoundHigh=0.5)]
        if target:
            frames.append(self.frame(TARGET, TargetAngle=TARGET_RAD))
        if sensors:
            volts = tps if tps is not None else TpsVoltages(*tps_voltages(angle, SENSORS_12BIT))
            frames.append(self.frame(SENSORS, Tps1Voltage=volts.tps1_v, Tps2Voltage=volts.tps2_v))
        if send_status:
            frames.append(status if status is not None else self.frame(STATUS, ThrottleAngle=angle))
        return self.node.on_batch(frames)

    def answer(self, replies: list[can.Message]) -> tuple[str, bool, float]:
        """(fail-safe reason, Enable, volts) of an answer: diag then command."""
        diag_frame, command_frame = replies
        assert (diag_frame.arbitration_id, command_frame.arbitration_id) == (0x130, 0x0F0)
        diag = cast(dict[str, Any], self.contract.message(CONTROLLER_DIAG).decode(bytes(diag_frame.data)))
        command = cast(dict[str, float], self.contract.message(COMMAND).decode(bytes(command_frame.data), False))
        return str(diag[FAIL_SAFE_SIGNAL]), command["Enable"] == 1, float(command["VoltageRequest"])


def corrupt(msg: can.Message) -> can.Message:
    """The same frame with a bad CRC."""
    data = bytes([msg.data[0] ^ 0xFF]) + bytes(msg.data[1:])
    return can.Message(arbitration_id=msg.arbitration_id, is_extended_id=False, data=data)


def assert_safe(rig: Rig, replies: list[can.Message], reason: str) -> None:
    assert rig.answer(replies) == (reason, False, 0.0)


def assert_driving(rig: Rig, replies: list[can.Message]) -> None:
    reason, enable, _ = rig.answer(replies)
    assert (reason, enable) == ("normal", True)


# -- each reason, within one status ------------------------------------------------------

GOOD_TPS = TpsVoltages(*tps_voltages(0.35, SENSORS_12BIT))
#: reason -> (sensor frame, status angle) of a period that shows it; the plate is at 0.35 rad.
FAULTY_PERIODS: dict[str, tuple[TpsVoltages, float]] = {
    "tps_out_of_range": (TpsVoltages(0.0, GOOD_TPS.tps2_v), 0.35),  # TPS1 open circuit
    "tps_disagreement": (TpsVoltages(GOOD_TPS.tps1_v, GOOD_TPS.tps2_v + 0.2), 0.35),  # TPS2 0.2 V off (0.079 rad)
    "angle_out_of_range": (GOOD_TPS, 1.65),  # beyond pi/2 + 0.05
    "angle_tps_mismatch": (GOOD_TPS, 0.45),  # 0.1 rad off the tracks' angle
}


@pytest.mark.parametrize("reason", FAULTY_PERIODS)
def test_an_implausible_status_trips_the_safe_state_at_once(contract: Contract, reason: str) -> None:
    rig = Rig(contract)
    assert_driving(rig, rig.period())
    tps, status_angle = FAULTY_PERIODS[reason]
    assert_safe(rig, rig.period(tps=tps, status=rig.frame(STATUS, ThrottleAngle=status_angle)), reason)
    assert rig.node.counters.safe_state_entries == {reason: 1}
    assert rig.node.report()["fail_safe"]["reason"] == reason


def test_a_shorted_track_is_out_of_range(contract: Contract) -> None:
    rig = Rig(contract)
    rig.period()
    assert_safe(rig, rig.period(tps=TpsVoltages(GOOD_TPS.tps1_v, 5.0)), "tps_out_of_range")


def test_missing_references_and_a_non_finite_output_trip_it(contract: Contract) -> None:
    rig = Rig(contract)
    assert_safe(rig, rig.period(target=False), "no_fresh_target")  # no target ever came
    rig = Rig(contract)
    rig.period()
    for _ in range(N):
        assert_driving(rig, rig.period(target=False))  # N statuses without a new target: still fresh
    assert_safe(rig, rig.period(target=False), "no_fresh_target")
    rig = Rig(contract)
    rig.period()
    rig.node.state = rig.node.state._replace(eta_hat=math.inf)
    assert_safe(rig, rig.period(), "non_finite_output")
    assert rig.node.counters.safe_state_entries == {"non_finite_output": 1}


def test_limits_that_leave_no_room_trip_it(contract: Contract) -> None:
    rig = Rig(contract)
    frames = [
        rig.frame(TARGET, TargetAngle=0.4),
        rig.frame(LIMITS, EnvelopeLow=0.4, EnvelopeHigh=0.4, BoundLow=0.0, BoundHigh=0.4),
        rig.frame(STATUS, ThrottleAngle=0.1),
    ]
    assert_safe(rig, rig.node.on_batch(frames), "limits_leave_no_room")


def test_n_rejected_statuses_trip_it_and_the_next_status_is_answered_safe(contract: Contract) -> None:
    rig = Rig(contract)
    assert_driving(rig, rig.period())
    for _ in range(N):  # nothing to answer: the ETB holds the last command, then its timeout applies 0 V
        assert rig.period(status=corrupt(rig.frame(STATUS, ThrottleAngle=0.35))) == []
    assert rig.node.counters.safe_state_entries == {"status_missing": 1}  # the N-th: latched
    assert_safe(rig, rig.period(), "status_missing")  # the status that ends the gap
    assert rig.node.counters.statuses == 2


def test_fewer_than_n_rejected_statuses_are_tolerated(contract: Contract) -> None:
    rig = Rig(contract)
    rig.period()
    for _ in range(N - 1):
        assert rig.period(status=corrupt(rig.frame(STATUS, ThrottleAngle=0.35))) == []
    assert_driving(rig, rig.period())
    assert rig.node.counters.safe_state_entries == {}


def test_n_periods_without_a_status_trip_it(contract: Contract) -> None:
    rig = Rig(contract)
    rig.period()
    for _ in range(N):  # the rig's target marks each period: the next one tells that a status did not come
        assert rig.period(send_status=False) == []
    assert rig.node.counters.safe_state_entries == {}
    assert rig.period(send_status=False) == []  # its target: N periods without a status
    assert rig.node.counters.safe_state_entries == {"status_missing": 1}
    assert_safe(rig, rig.period(), "status_missing")


def test_a_counter_jump_of_n_trips_it_on_the_next_status(contract: Contract) -> None:
    rig = Rig(contract)
    rig.period()
    rig.encoders[STATUS].counter = (rig.encoders[STATUS].counter + N) % 16  # N statuses lost on the way
    rig.encoders[TARGET].counter = (rig.encoders[TARGET].counter + N) % 16  # (the rig's too: nothing to count)
    assert_safe(rig, rig.node.on_batch([rig.frame(TARGET, TargetAngle=0.4), rig.frame(STATUS, ThrottleAngle=0.35)]),
                "status_missing")  # fmt: skip


def test_a_frozen_status_counter_trips_it(contract: Contract) -> None:
    rig = Rig(contract)
    frozen = rig.frame(STATUS, ThrottleAngle=0.35)
    assert_driving(rig, rig.period(status=frozen))
    for _ in range(N):
        assert rig.period(status=frozen) == []
    assert rig.node.receiver.stats.rejected == {f"{STATUS}:stale_counter": N}
    assert_safe(rig, rig.period(), "status_counter_frozen")  # the counter moves again
    assert rig.node.counters.safe_state_entries == {"status_counter_frozen": 1}


def test_missing_sensor_frames_trip_it_once_they_have_come(contract: Contract) -> None:
    rig = Rig(contract)
    assert_driving(rig, rig.period(sensors=False))  # a throttle that never sends them: status alone
    rig.period()
    for _ in range(N - 1):
        assert_driving(rig, rig.period(sensors=False))
    assert_safe(rig, rig.period(sensors=False), "sensors_missing")


def test_a_silent_bus_is_found_on_the_next_status(contract: Contract) -> None:
    rig = Rig(contract)
    rig.node.note_bus_silence()  # before any status: the watchdog is not armed
    assert_driving(rig, rig.period())
    rig.node.note_bus_silence()
    assert rig.node.counters.safe_state_entries == {}  # nothing to report into the silence
    assert_safe(rig, rig.period(), "status_missing")


@pytest.mark.parametrize("silence_timeout_s", [0.02, 5.0])
def test_serve_notes_a_silent_bus(contract: Contract, silence_timeout_s: float) -> None:
    """A silence of 0.2 s trips a 20 ms watchdog; one given 5 s (``--silence-timeout``) lets it pass."""
    params = ControllerParams(fail_safe=FAIL_SAFE).with_silence_timeout(silence_timeout_s)
    assert params.fail_safe == replace(FAIL_SAFE, silence_timeout_s=silence_timeout_s)
    rig = Rig(contract, params)
    channel = f"failsafe-{id(rig)}"
    ecu_bus = can.Bus(interface="virtual", channel=channel, ignore_config=True)
    etb_bus = can.Bus(interface="virtual", channel=channel, ignore_config=True)
    stop = threading.Event()
    server = threading.Thread(target=serve, args=(ecu_bus, rig.node, stop))
    server.start()
    try:

        def period_over_the_bus() -> tuple[str, bool, float]:
            for name, values in ((LIMITS, {"EnvelopeLow": 0.4, "EnvelopeHigh": 0.4, "BoundLow": 0.0, "BoundHigh": 0.5}),
                                 (TARGET, {"TargetAngle": 0.4}), (STATUS, {"ThrottleAngle": 0.35})):  # fmt: skip
                etb_bus.send(rig.encoders[name].encode(values))
            replies = [etb_bus.recv(timeout=10.0) for _ in range(2)]
            assert all(r is not None for r in replies)
            return rig.answer(replies)  # type: ignore[arg-type]

        assert period_over_the_bus()[:2] == ("normal", True)
        # Ten of the short timeouts: the server's recv times out at least once in them.
        stop.wait(0.2)
        if silence_timeout_s < 0.2:
            assert period_over_the_bus() == ("status_missing", False, 0.0)
        else:
            assert period_over_the_bus()[:2] == ("normal", True)
    finally:
        stop.set()
        server.join()
        ecu_bus.shutdown()
        etb_bus.shutdown()


# -- the recovery rule ---------------------------------------------------------------------


def test_recovery_after_m_plausible_statuses_and_not_before(contract: Contract) -> None:
    rig = Rig(contract)
    rig.period()
    assert_safe(rig, rig.period(tps=TpsVoltages(0.0, GOOD_TPS.tps2_v)), "tps_out_of_range")
    for _ in range(M - 1):
        assert_safe(rig, rig.period(), "tps_out_of_range")  # cleared, but latched
    assert_driving(rig, rig.period())  # the M-th plausible status is the law's again
    report = rig.node.report()["fail_safe"]
    assert report == {"reason": None, "entries": {"tps_out_of_range": 1}, "statuses_in_safe_state": M, "recoveries": 1}


def test_no_recovery_while_the_cause_persists(contract: Contract) -> None:
    rig = Rig(contract)
    rig.period()
    open_circuit = TpsVoltages(0.0, GOOD_TPS.tps2_v)
    for _ in range(5):  # an intermittent contact: M - 1 good statuses between the bad ones
        assert_safe(rig, rig.period(tps=open_circuit), "tps_out_of_range")
        for _ in range(M - 1):
            assert_safe(rig, rig.period(), "tps_out_of_range")
    assert_safe(rig, rig.period(angle=0.35, status=rig.frame(STATUS, ThrottleAngle=0.5)), "angle_tps_mismatch")
    assert rig.node.counters.recoveries == 0
    assert rig.node.counters.safe_state_entries == {"tps_out_of_range": 1}  # one entry; the reason follows the cause
    assert rig.node.counters.safe_commands == {"tps_out_of_range": 5 * M, "angle_tps_mismatch": 1}


def test_the_safe_state_does_not_step_the_law_and_recovery_resets_the_pid_integral(contract: Contract) -> None:
    rig = Rig(contract, replace(ControllerParams(), law="pid"))
    rig.period()
    rig.period()
    integral = rig.node.state.integral_rad_s
    assert integral != 0.0
    rig.period(tps=TpsVoltages(0.0, GOOD_TPS.tps2_v))
    for _ in range(M - 1):
        rig.period()
        assert rig.node.state.integral_rad_s == integral  # not stepped
    rig.period()
    assert rig.node.state.integral_rad_s == pytest.approx((TARGET_RAD - 0.35) * rig.node.params.period_s)


def test_recovery_keeps_eta_hat(contract: Contract) -> None:
    rig = Rig(contract)
    for _ in range(3):
        rig.period()
    eta_hat = rig.node.state.eta_hat
    assert eta_hat > 0
    rig.period(tps=TpsVoltages(0.0, GOOD_TPS.tps2_v))
    for _ in range(M):
        rig.period()
    assert rig.node.counters.recoveries == 1 and rig.node.state.eta_hat > eta_hat  # kept, and adapting again


def test_the_reason_codes_are_the_dbc_value_table(contract: Contract) -> None:
    choices = contract.message(CONTROLLER_DIAG).get_signal_by_name(FAIL_SAFE_SIGNAL).choices
    assert choices is not None
    assert {str(name) for name in choices.values()} == {"normal", *REASONS} and str(choices[0]) == "normal"


# -- plausibility as properties ------------------------------------------------------------

#: Inside the end stops' margins by one step of the DBC's angle (1e-4 rad).
PLAUSIBLE_ANGLES = st.floats(-FAIL_SAFE.angle_margin_rad + 1e-4, math.pi / 2 + FAIL_SAFE.angle_margin_rad - 1e-4)
#: 4 sigma of 10 mV rms per track: the noise the thresholds are designed for, at its tail.
TRACK_NOISE = st.floats(-0.04, 0.04)


@settings(max_examples=300, deadline=None)
@given(angle=PLAUSIBLE_ANGLES, noise1=TRACK_NOISE, noise2=TRACK_NOISE)
def test_a_consistent_track_pair_is_plausible(angle: float, noise1: float, noise2: float) -> None:
    ideal = tps_voltages(angle, replace(SENSORS_12BIT, adc_bits=0))
    quantised = tps_voltages(angle, SENSORS_12BIT)
    assert abs(quantised.tps1_v - ideal.tps1_v) <= 0.5 * 5.0 / 4095 + 1e-12  # the ADC is where it should be
    tps = TpsVoltages(round(quantised.tps1_v + noise1, 4), round(quantised.tps2_v + noise2, 4))  # + the DBC's 0.1 mV
    assert check_status(Measurement(round(angle, 4), 0.0), tps, FAIL_SAFE) is None


#: The disagreement threshold as an error of TPS1 + TPS2 against the reference (4 V per pi/2 rad).
SUM_THRESHOLD_V = FAIL_SAFE.tps_disagreement_rad * 4.0 / (math.pi / 2)


@settings(max_examples=300, deadline=None)
@given(tps1=st.floats(0.0, 5.0), sum_error=st.floats(SUM_THRESHOLD_V * (1 + 1e-6), 5.0), sign=st.sampled_from((-1, 1)))
def test_tracks_that_disagree_beyond_the_threshold_are_flagged(tps1: float, sum_error: float, sign: int) -> None:
    tps = TpsVoltages(tps1, 5.0 - tps1 + sign * sum_error)
    in_range = all(FAIL_SAFE.tps_low_v <= v <= FAIL_SAFE.tps_high_v for v in tps)
    angle1, angle2 = track_angles(tps, FAIL_SAFE.sensors)
    assert abs(angle1 - angle2) > FAIL_SAFE.tps_disagreement_rad
    assert check_status(Measurement(0.5 * (angle1 + angle2), 0.0), tps, FAIL_SAFE) == (
        "tps_disagreement" if in_range else "tps_out_of_range"
    )


@settings(max_examples=300, deadline=None)
@given(tps1=st.floats(FAIL_SAFE.tps_low_v, FAIL_SAFE.tps_high_v), fraction=st.floats(-0.999, 0.999))
def test_tracks_that_agree_within_the_threshold_are_not_flagged(tps1: float, fraction: float) -> None:
    tps = TpsVoltages(tps1, 5.0 - tps1 + fraction * SUM_THRESHOLD_V)
    angle1, angle2 = track_angles(tps, FAIL_SAFE.sensors)
    # (The status angle is the tracks' mean: near the rails it may be beyond the end stops' margin.)
    assert check_status(Measurement(0.5 * (angle1 + angle2), 0.0), tps, FAIL_SAFE) in (
        None, "tps_out_of_range", "angle_out_of_range",
    )  # fmt: skip


def test_parameters_whose_good_angles_read_out_of_range_are_refused() -> None:
    from etcs_common.config import build
    from etcs_common.errors import ConfigError

    with pytest.raises(ConfigError, match=r"fail_safe\.tps_low_v"):
        build(ControllerParams, {"fail_safe": {"tps_low_v": 0.45}}, source="x.yaml")


# -- no false alarm in closed loop ---------------------------------------------------------

SCENARIO_FILES = sorted(SCENARIOS.glob("*.yaml")) + sorted((SCENARIOS / "realistic").glob("*.yaml"))


def _assert_no_fail_safe(path: Path, contract: Contract, tmp_path: Path, noise_v_rms: float | None = None) -> None:
    scenario, params = load_scenario(path), load_controller_params(path)
    if noise_v_rms is not None:
        sensors = replace(scenario.plant.realism.sensors, noise_v_rms=noise_v_rms)
        scenario = replace(
            scenario, plant=replace(scenario.plant, realism=replace(scenario.plant.realism, sensors=sensors))
        )
    run = run_virtual(scenario, params, contract, "lockstep", log_path=tmp_path / "bus.log")
    assert run.controller["fail_safe"] == {"reason": None, "entries": {}, "statuses_in_safe_state": 0, "recoveries": 0}
    assert run.controller["safe_commands"] == {}
    assert run.controller["receive"]["accepted"][SENSORS] >= scenario.ticks  # the checks really ran
    column = run.emulator.trace["ecu_fail_safe"]
    assert np.all(column == 0.0)  # reported in every row, and normal
    from_log = trace_from_log(tmp_path / "bus.log", contract).trace["ecu_fail_safe"]
    assert np.all(from_log[:-1] == 0.0)  # the last status's answer may come after the log closed


@pytest.mark.parametrize("path", SCENARIO_FILES, ids=lambda p: f"{p.parent.name}/{p.stem}")
def test_no_false_alarm_on_the_scenarios(path: Path, contract: Contract, tmp_path: Path) -> None:
    _assert_no_fail_safe(path, contract, tmp_path)


def test_no_false_alarm_with_10_mv_of_sensor_noise(contract: Contract, tmp_path: Path) -> None:
    _assert_no_fail_safe(SCENARIOS / "realistic" / "case2.yaml", contract, tmp_path, noise_v_rms=0.010)


# -- end to end: the emulator's fault scenarios (scenarios/faults/) ------------------------

FAULTS = SCENARIOS / "faults"


def _fault_run(name: str, contract: Contract) -> tuple[dict[str, Any], Any, int, int, dict[str, int]]:
    """(controller report, trace, first and past-last row of the fault, the DBC's reason codes)."""
    path = FAULTS / f"{name}.yaml"
    run = run_virtual(load_scenario(path), load_controller_params(path), contract, "lockstep")
    assert run.emulator.completed
    trace = run.emulator.trace
    rows = np.nonzero(trace["faults_active"] > 0)[0]
    choices = contract.message(CONTROLLER_DIAG).get_signal_by_name(FAIL_SAFE_SIGNAL).choices
    assert choices is not None
    return run.controller, trace, int(rows[0]), int(rows[-1]) + 1, {str(n): int(c) for c, n in choices.items()}


def test_a_tps_disagreement_is_caught_on_its_first_status_and_recovered_m_statuses_after_it(contract: Contract) -> None:
    report, trace, start, end, codes = _fault_run("tps_disagreement", contract)
    code = trace["ecu_fail_safe"]
    safe = slice(start, end + M - 1)  # the faulty statuses, then M - 1 plausible ones answered 0 V
    assert np.all(code[:start] == 0) and np.all(code[safe] == codes["tps_disagreement"])
    assert np.all(trace["u_request"][safe] == 0.0) and np.all(code[end + M - 1 : -1] == 0)
    assert report["fail_safe"] == {
        "reason": None, "entries": {"tps_disagreement": 1}, "statuses_in_safe_state": end - start + M - 1,
        "recoveries": 1,
    }  # fmt: skip
    assert abs(trace["theta"][-1] - trace["theta_ref"][-1]) < 0.008  # tracking again


@pytest.mark.parametrize(("name", "reason"), [("status_counter_freeze", "status_counter_frozen"),
                                              ("status_silence", "status_missing")])  # fmt: skip
def test_a_status_outage_is_latched_after_n_periods_and_answered_safe_when_it_ends(
    contract: Contract, name: str, reason: str
) -> None:
    report, trace, start, end, codes = _fault_run(name, contract)
    code = trace["ecu_fail_safe"]
    # Nothing is answered during the outage (the last diag, normal, stays in the trace); the
    # ETB's command timeout applies 0 V. The status that ends it is faulty (the gap is known then),
    # and M plausible ones follow; the last of them is the law's again.
    assert np.all(code[:end] == 0) and np.all(code[end : end + M] == codes[reason])
    assert np.all(trace["u_request"][end : end + M] == 0.0) and np.all(code[end + M : -1] == 0)
    assert trace["command_timeout"][start + 25 : end].all() and not trace["command_timeout"][end:].any()
    assert report["fail_safe"] == {"reason": None, "entries": {reason: 1}, "statuses_in_safe_state": M,
                                   "recoveries": 1}  # fmt: skip
    assert abs(trace["theta"][-1] - trace["theta_ref"][-1]) < 0.008
