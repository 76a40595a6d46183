"""The ECU node: frames in, frames out. It never owns the bus (opendbc style).

It keeps the latest valid ETC_Target and ETC_Limits and answers every valid ETC_Status
with an ETC_ControllerDiag and an ETC_Command (the command last: it is the emulator's
lock-step trigger). A reference older than ``stale_after_periods`` control periods, or
limits that leave no room (k_a1 <= 0 or k_b1 <= 0), make it command the motor off
(Enable = 0) and count why, instead of running the law on bad data.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import can

from controller import laws
from controller.params import LAWS, ControllerParams
from dbc.contract import COMMAND, CONTROLLER_DIAG, LIMITS, STATUS, TARGET, Contract
from etcs_common.errors import BusConflictError, FrameError
from etcs_common.signals import Measurement, Reference

LAW_CODES = {name: i + 1 for i, name in enumerate(LAWS)}
#: Valid frames of this node's own messages sent by someone else before it stops: a second
#: ECU sends a thousand a second; a random frame passes the CRC once in 256.
FOREIGN_FRAMES_TO_ABORT = 3


@dataclass
class ControllerCounters:
    statuses: int = 0  # statuses answered
    skipped_statuses: int = 0  # older statuses of a backlog, not answered
    commands: int = 0
    safe_commands: dict[str, int] = field(default_factory=dict)  # reason -> count

    def safe(self, reason: str) -> None:
        self.safe_commands[reason] = self.safe_commands.get(reason, 0) + 1


class ControllerNode:
    """Reference ECU firmware around a pure control law."""

    def __init__(self, params: ControllerParams, contract: Contract, *, stale_after_periods: int = 10) -> None:
        self.params = params
        # The reference ECU measures from ETC_Status; ETC_Sensors (raw TPS) is for firmware
        # that reads the position sensors itself, and is left undecoded here.
        self.receiver = contract.receiver((STATUS, TARGET, LIMITS), own=(COMMAND, CONTROLLER_DIAG))
        self._command = contract.encoder(COMMAND)
        self._diag = contract.encoder(CONTROLLER_DIAG)
        self._limits_stale_after = max(stale_after_periods, 10 * round(contract.cycle_time_s(LIMITS) / params.period_s))
        self._target_stale_after = stale_after_periods
        self.state = laws.initial_state(params)
        self.counters = ControllerCounters()
        self._target: tuple[float, float, float] | None = None
        self._limits: tuple[float, float, float, float] | None = None
        self._target_age = self._limits_age = 0
        self.last_output: laws.LawOutput | None = None

    def on_message(self, msg: can.Message) -> list[can.Message]:
        return self.on_batch([msg])

    def on_batch(self, msgs: list[can.Message]) -> list[can.Message]:
        """Take frames received together; answer only the newest status among them.

        A controller that fell behind must not work off a backlog of old statuses (each
        answer would be a period late, and a late command near a barrier can push the
        plate through it): the older ones are counted as skipped.
        """
        newest_status = None
        for msg in msgs:
            checked = self.receiver.check(msg)
            if checked is None:
                continue
            name, v = checked
            if name == TARGET:
                self._target = (v["TargetAngle"], v["TargetRate"], v["TargetAccel"])
                self._target_age = 0
            elif name == LIMITS:
                self._limits = (v["EnvelopeLow"], v["EnvelopeHigh"], v["BoundLow"], v["BoundHigh"])
                self._limits_age = 0
            elif name == STATUS:
                if newest_status is not None:
                    self.counters.skipped_statuses += 1
                self._target_age += 1
                self._limits_age += 1
                # The reference as it stood when this status came: frames after it belong to the next period.
                newest_status = (
                    Measurement(v["ThrottleAngle"], v["AngularRate"]), self._fresh_target(), self._fresh_limits()
                )  # fmt: skip
        foreign = self.receiver.stats.foreign_own_frames
        if foreign and sum(foreign.values()) >= FOREIGN_FRAMES_TO_ABORT:
            counts = ", ".join(f"{n} {name}" for name, n in sorted(foreign.items()))
            raise BusConflictError(
                f"another ECU sends this controller's frames on the bus ({counts} valid frames it did not send): "
                "two rigs on one channel? Give each its own channel"
            )
        if newest_status is None:
            return []
        replies = self._control(*newest_status)
        for reply in replies:
            self.receiver.note_sent(reply)
        return replies

    def _fresh_target(self) -> tuple[float, float, float] | None:
        return self._target if self._target_age <= self._target_stale_after + 1 else None

    def _fresh_limits(self) -> tuple[float, float, float, float] | None:
        return self._limits if self._limits_age <= self._limits_stale_after + 1 else None

    def _reference(
        self, target: tuple[float, float, float] | None, limits: tuple[float, float, float, float] | None
    ) -> tuple[Reference | None, str]:
        if target is None:
            return None, "no_fresh_target"
        if limits is None:
            return None, "no_fresh_limits"
        ref = Reference(*target, *limits)
        k_a1, k_b1 = laws.error_limits(ref)
        if not (k_a1 > 0 and k_b1 > 0):
            return None, "limits_leave_no_room"
        return ref, ""

    def _control(
        self,
        measurement: Measurement,
        target: tuple[float, float, float] | None,
        limits: tuple[float, float, float, float] | None,
    ) -> list[can.Message]:
        self.counters.statuses += 1
        ref, reason = self._reference(target, limits)
        if ref is None:
            self.counters.safe(reason)
            return [self._command.encode({"Enable": 0.0, "VoltageRequest": 0.0})]
        out, self.state = laws.step(measurement, ref, self.params, self.state, self.params.period_s)
        self.last_output = out
        try:
            frames = [
                self._diag.encode(
                    {
                        "Law": float(LAW_CODES[self.params.law]),
                        "EtaHat": out.eta_hat,
                        "TrackingError": out.z1_rad,
                        "VirtualError": out.z2_rad_s,
                    }
                ),
                self._command.encode({"Enable": 1.0, "VoltageRequest": out.voltage_v}),
            ]
        except FrameError:
            self.counters.safe("non_finite_output")
            return [self._command.encode({"Enable": 0.0, "VoltageRequest": 0.0})]
        self.counters.commands += 1
        return frames

    def report(self) -> dict[str, Any]:
        return {
            "law": self.params.law,
            "statuses": self.counters.statuses,
            "skipped_statuses": self.counters.skipped_statuses,
            "commands": self.counters.commands,
            "safe_commands": dict(self.counters.safe_commands),
            "barrier_exits": self.state.barrier_exits,
            "eta_hat": self.state.eta_hat if math.isfinite(self.state.eta_hat) else None,
            "receive": self.receiver.stats.as_dict(),
        }


def serve(
    bus: can.BusABC,
    node: ControllerNode,
    stop: threading.Event,
    *,
    idle_timeout_s: float | None = None,
) -> None:
    """Answer frames on ``bus`` until ``stop`` is set (or ``idle_timeout_s`` of silence once started)."""
    last_status_seen: float | None = None
    while not stop.is_set():
        msg = bus.recv(timeout=0.05)
        now = time.monotonic()
        if msg is None:
            if idle_timeout_s is not None and last_status_seen is not None and now - last_status_seen > idle_timeout_s:
                return
            continue
        last_status_seen = now
        batch = [msg]
        while len(batch) < 64 and (more := bus.recv(timeout=0.0)) is not None:  # what else is already queued
            batch.append(more)
        for reply in node.on_batch(batch):
            bus.send(reply)
