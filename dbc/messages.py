"""The contract's messages as domain values.

Per message, a builder (domain values → the signal dict an encoder takes) and a parser
(a receiver's decoded signals → domain values), in the style of opendbc's per-message
builders. The emulator, the reference ECU, the log readers and every command over a log
use these. The signal names are :mod:`dbc.contract`'s, which checks them against the DBC
when it loads (importable from here too); nothing else spells a signal name. Layout, scale
and range stay in the DBC.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import NamedTuple

import numpy as np

from dbc.contract import (
    COMMAND_ENABLE,
    COMMAND_VOLTAGE,
    DIAG_ETA_HAT,
    DIAG_FAIL_SAFE,
    DIAG_LAW,
    DIAG_TRACKING_ERROR,
    DIAG_VIRTUAL_ERROR,
    FAULT_STATUS_ACTIVE,
    FAULT_STATUS_COUNT,
    FAULT_STATUS_LAST_COMMAND,
    FAULT_STATUS_RIG_CONTROL,
    LIMITS,
    LIMITS_SIGNALS,
    RIG_ACTIVATE,
    RIG_DURATION,
    RIG_KIND,
    RIG_TARGET,
    RIG_VALUE,
    RIG_VALUE_GIVEN,
    SENSORS_CURRENT,
    SENSORS_TPS1,
    SENSORS_TPS2,
    STATUS_ANGLE,
    STATUS_APPLIED_VOLTAGE,
    STATUS_END_STOP,
    STATUS_RATE,
    STATUS_REJECTED,
    STATUS_SATURATED,
    STATUS_TIMEOUT,
    TARGET_ACCEL,
    TARGET_ANGLE,
    TARGET_RATE,
    Contract,
)
from etcs_common.signals import Measurement, Reference

Signals = Mapping[str, float]

#: A 1-bit flag reads as set from half its scale up (decoded flags are 0.0 or 1.0).
_SET = 0.5


class Status(NamedTuple):
    """ETC_Status: the throttle's state and the ETB's flags."""

    angle_rad: float
    rate_rad_s: float
    applied_voltage_v: float
    command_timeout: bool
    supply_saturated: bool
    end_stop_contact: bool
    command_rejected: bool

    @property
    def measurement(self) -> Measurement:
        return Measurement(self.angle_rad, self.rate_rad_s)


def status_signals(status: Status) -> dict[str, float]:
    return {
        STATUS_TIMEOUT: float(status.command_timeout),
        STATUS_SATURATED: float(status.supply_saturated),
        STATUS_END_STOP: float(status.end_stop_contact),
        STATUS_REJECTED: float(status.command_rejected),
        STATUS_ANGLE: status.angle_rad,
        STATUS_RATE: status.rate_rad_s,
        STATUS_APPLIED_VOLTAGE: status.applied_voltage_v,
    }


def parse_measurement(values: Signals) -> Measurement:
    """``parse_status(values).measurement``, without the flags (the ECU's every period)."""
    return Measurement(values[STATUS_ANGLE], values[STATUS_RATE])


def parse_status(values: Signals) -> Status:
    return Status(
        values[STATUS_ANGLE], values[STATUS_RATE], values[STATUS_APPLIED_VOLTAGE],
        values[STATUS_TIMEOUT] >= _SET, values[STATUS_SATURATED] >= _SET,
        values[STATUS_END_STOP] >= _SET, values[STATUS_REJECTED] >= _SET,
    )  # fmt: skip


class Sensors(NamedTuple):
    """ETC_Sensors: the raw sensor view (TPS voltages after the ADC, motor current)."""

    tps1_v: float
    tps2_v: float
    motor_current_a: float


def sensors_signals(sensors: Sensors) -> dict[str, float]:
    return {SENSORS_TPS1: sensors.tps1_v, SENSORS_TPS2: sensors.tps2_v, SENSORS_CURRENT: sensors.motor_current_a}


def parse_sensors(values: Signals) -> Sensors:
    return Sensors(values[SENSORS_TPS1], values[SENSORS_TPS2], values[SENSORS_CURRENT])


class Target(NamedTuple):
    """ETC_Target: the reference angle and its derivatives."""

    angle_rad: float
    rate_rad_s: float
    accel_rad_s2: float


class Limits(NamedTuple):
    """ETC_Limits: the phase's envelope (Y_l, Y_h) and angle bounds (k_c low, k_c high)."""

    envelope_low_rad: float
    envelope_high_rad: float
    bound_low_rad: float
    bound_high_rad: float


def target_signals(ref: Reference) -> dict[str, float]:
    return {TARGET_ANGLE: ref.angle_rad, TARGET_RATE: ref.rate_rad_s, TARGET_ACCEL: ref.accel_rad_s2}


def parse_target(values: Signals) -> Target:
    return Target(values[TARGET_ANGLE], values[TARGET_RATE], values[TARGET_ACCEL])


def limits_signals(ref: Reference) -> dict[str, float]:
    return dict(zip(LIMITS_SIGNALS, ref[3:], strict=True))


def parse_limits(values: Signals) -> Limits:
    return Limits(*(values[name] for name in LIMITS_SIGNALS))


def reference_from(target: Target, limits: Limits) -> Reference:
    """The Reference the rest of the car asks for: ETC_Target + ETC_Limits."""
    return Reference(*target, *limits)


def command_signals(*, enable: bool, voltage_v: float) -> dict[str, float]:
    return {COMMAND_ENABLE: float(enable), COMMAND_VOLTAGE: voltage_v}


def commanded_voltage(values: Signals) -> float:
    """The Enable rule: the requested voltage with the H-bridge enabled, else 0 V."""
    return values[COMMAND_VOLTAGE] if values[COMMAND_ENABLE] >= _SET else 0.0


def commanded_voltages(signals: Mapping[str, np.ndarray]) -> np.ndarray:
    """The Enable rule over decoded columns of ETC_Command (a log's commands at once)."""
    return np.where(signals[COMMAND_ENABLE] >= _SET, signals[COMMAND_VOLTAGE], 0.0)


class Diag(NamedTuple):
    """ETC_ControllerDiag: the ECU's law, fail-safe reason code, and internal errors."""

    law_code: int
    fail_safe_code: int
    eta_hat: float
    tracking_error_rad: float
    virtual_error_rad_s: float


def diag_signals(diag: Diag) -> dict[str, float]:
    return {
        DIAG_LAW: float(diag.law_code),
        DIAG_FAIL_SAFE: float(diag.fail_safe_code),
        DIAG_ETA_HAT: diag.eta_hat,
        DIAG_TRACKING_ERROR: diag.tracking_error_rad,
        DIAG_VIRTUAL_ERROR: diag.virtual_error_rad_s,
    }


def parse_diag(values: Signals) -> Diag:
    return Diag(
        round(values[DIAG_LAW]), round(values[DIAG_FAIL_SAFE]), values[DIAG_ETA_HAT],
        values[DIAG_TRACKING_ERROR], values[DIAG_VIRTUAL_ERROR],
    )  # fmt: skip


class FaultStatus(NamedTuple):
    """ETC_FaultStatus: the rig's report of its injected faults."""

    rig_control: bool
    last_rig_command: int
    active_mask: int
    active_count: int


def fault_status_signals(status: FaultStatus) -> dict[str, float]:
    return {
        FAULT_STATUS_RIG_CONTROL: float(status.rig_control),
        FAULT_STATUS_LAST_COMMAND: float(status.last_rig_command),
        FAULT_STATUS_ACTIVE: float(status.active_mask),
        FAULT_STATUS_COUNT: float(status.active_count),
    }


def parse_fault_status(values: Signals) -> FaultStatus:
    return FaultStatus(
        values[FAULT_STATUS_RIG_CONTROL] >= _SET, round(values[FAULT_STATUS_LAST_COMMAND]),
        round(values[FAULT_STATUS_ACTIVE]), round(values[FAULT_STATUS_COUNT]),
    )  # fmt: skip


class RigFaultCommand(NamedTuple):
    """ETC_RigFaultCommand: switch one injected fault on or off at run time."""

    activate: bool
    kind_code: int
    target_code: int
    value: float | None  # None: the command gives no value (the fault's default applies)
    duration_s: float | None  # None: until switched off


def parse_rig_fault_command(values: Signals) -> RigFaultCommand:
    duration = values[RIG_DURATION]
    return RigFaultCommand(
        values[RIG_ACTIVATE] >= _SET, round(values[RIG_KIND]), round(values[RIG_TARGET]),
        values[RIG_VALUE] if values[RIG_VALUE_GIVEN] >= _SET else None, duration if duration > 0 else None,
    )  # fmt: skip


def rig_fault_command_signals(command: RigFaultCommand) -> dict[str, float]:
    return {
        RIG_ACTIVATE: float(command.activate),
        RIG_VALUE_GIVEN: float(command.value is not None),
        RIG_KIND: float(command.kind_code),
        RIG_TARGET: float(command.target_code),
        RIG_VALUE: command.value if command.value is not None else 0.0,
        RIG_DURATION: command.duration_s if command.duration_s is not None else 0.0,
    }


def limits_raw(contract: Contract) -> Callable[[Reference], tuple[int, ...]]:
    """ETC_Limits' raw values for a Reference (what the bus would carry), to tell whether a value changed.

    The signals' offsets and scales are read from the DBC once, here, not in every period.
    """
    message = contract.message(LIMITS)
    layout = [(s.offset, s.scale) for s in map(message.get_signal_by_name, LIMITS_SIGNALS)]

    def raw(ref: Reference) -> tuple[int, ...]:
        return tuple(round((value - offset) / scale) for value, (offset, scale) in zip(ref[3:], layout, strict=True))

    return raw
