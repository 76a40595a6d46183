"""The ECU node: frames in, frames out. It never owns the bus (opendbc style).

It keeps the latest valid ETC_Target, ETC_Limits and ETC_Sensors and answers every valid
ETC_Status with an ETC_ControllerDiag and an ETC_Command (the command last: it is the
emulator's lock-step trigger). The law (:mod:`controller.laws`) and the plausibility
checks (:mod:`controller.plausibility`) are pure functions; this node holds the state.

Fail-safe. Before the law runs on a status, the node looks for a fault, in this order:

* the status itself came late: ``stale_after_periods`` (N, default 10) or more statuses
  were missing before it: rejected by the receiver (CRC, length, range, a repeated
  counter), lost (a counter jump; a reordered frame looks the same) or absent (N rig
  targets without a status), or the bus was silent for ``silence_timeout_s`` of wall time
  in :func:`serve` (``status_missing``; ``status_counter_frozen`` when all N repeated their
  counter);
* ``sensors_missing``: once an ETC_Sensors frame has come, N statuses in a row without one;
* the status and its sensor frame are implausible (:func:`controller.plausibility.check_status`:
  ``tps_out_of_range``, ``tps_disagreement``, ``angle_out_of_range``, ``angle_tps_mismatch``);
* the reference is stale or leaves no room (``no_fresh_target``, ``no_fresh_limits``,
  ``limits_leave_no_room``), or the law's output cannot be sent (``non_finite_output``).

Any of them puts the node in its latched *safe state*: it answers with 0 V and Enable = 0,
does not step the law, counts the entry per reason, and reports the reason's code in
ETC_ControllerDiag.FailSafe (the DBC's value table; 0 = normal) with every answer, so it
reaches the emulator's trace (``ecu_fail_safe``). The node answers valid statuses only:
during an outage of the statuses it enters (and counts) the safe state at the N-th missing
one but sends nothing, the ETB's own command timeout applies 0 V, and the first status
after the gap is answered with Enable = 0 and the reason.

Recovery rule: the node leaves the safe state on the ``recovery_statuses``-th (M, default
10) consecutive plausible status, and the law answers that status. A fault on any status
in between starts the count again (no recovery while the cause persists); the status that
ends a gap of missing ones is itself faulty (the gap is known only then). On leaving, the
PID integral is reset (it was built up before the fault, around another operating point;
the plate has since fallen towards limp-home), ABLF-DOB's observer restarts from d_hat = 0
(its state holds the speed before the fault), and eta_hat is kept (it estimates the plant's
disturbance bound, which the fault did not change, and the law was never stepped on an
implausible status, so it is not polluted by the fault). Recoveries are counted.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field
from typing import Any, NamedTuple, cast

import can

from controller import laws
from controller.params import LAWS, ControllerParams
from controller.plausibility import REASONS, Reason, TpsVoltages, check_status
from dbc.contract import (
    ACCEPTED,
    COMMAND,
    CONTROLLER_DIAG,
    LIMITS,
    REJECTED,
    SENSORS,
    STATUS,
    TARGET,
    Contract,
    FrameReceiver,
    Received,
)  # fmt: skip
from dbc.layout import LayoutReceiver, LayoutSender
from dbc.mapping import BusMapping
from dbc.messages import (
    DIAG_FAIL_SAFE,
    Diag,
    Limits,
    Target,
    command_signals,
    diag_signals,
    parse_limits,
    parse_measurement,
    parse_sensors,
    parse_target,
    reference_from,
)  # fmt: skip
from etcs_common.errors import BusConflictError, ContractError, FrameError
from etcs_common.heartbeat import Heartbeat
from etcs_common.sending import PatientSender
from etcs_common.signals import Measurement, Reference

LAW_CODES = {name: i + 1 for i, name in enumerate(LAWS)}


@dataclass
class ControllerCounters:
    statuses: int = 0  # valid statuses answered
    skipped_statuses: int = 0  # older statuses of a backlog, not answered
    commands: int = 0  # commands computed by the law
    safe_commands: dict[str, int] = field(default_factory=dict)  # reason in force -> 0 V commands (periods)
    safe_state_entries: dict[str, int] = field(default_factory=dict)  # reason -> times the safe state began
    recoveries: int = 0

    def safe(self, reason: str) -> None:
        self.safe_commands[reason] = self.safe_commands.get(reason, 0) + 1


class _Status(NamedTuple):
    """A valid status with what the node knew when it came (frames after it belong to the next period)."""

    measurement: Measurement
    target: Target | None
    limits: Limits | None
    tps: TpsVoltages | None  # None: no sensor frame since the previous status
    fault: Reason | None  # a timing fault found on its arrival (a gap before it, missing sensor frames)


class ControllerNode:
    """Reference ECU firmware around a pure control law, with a latched fail-safe."""

    def __init__(
        self, params: ControllerParams, contract: Contract, *, stale_after_periods: int | None = None,
        layout: BusMapping | None = None,
    ) -> None:  # fmt: skip
        """``layout``: the bus layout to speak (a mapping, :mod:`dbc.layout`); None: the built-in contract's."""
        self.params = params
        fail_safe = params.fail_safe
        self.receiver: FrameReceiver | LayoutReceiver
        self._layout: LayoutSender | None = None
        if layout is None:
            self.receiver = contract.receiver((STATUS, SENSORS, TARGET, LIMITS), own=(COMMAND, CONTROLLER_DIAG))
            limits_cycle_s = contract.cycle_time_s(LIMITS)
        else:
            self.receiver = LayoutReceiver(layout, "ecu")
            self._layout = LayoutSender(layout, "ecu", params.period_s)
            cycles = [(m.cycle_ms or 0.0) / 1000.0 for m in layout.messages
                      if "bound_low_rad" in {b.quantity for b in m.bindings}]  # fmt: skip
            limits_cycle_s = max(cycles, default=0.0)
        self._command = contract.encoder(COMMAND)
        self._diag = contract.encoder(CONTROLLER_DIAG)
        self._reason_codes = _reason_codes(contract)
        self._law_code = LAW_CODES[params.law]
        self._stale_after = fail_safe.stale_after_periods if stale_after_periods is None else stale_after_periods
        self._limits_stale_after = max(self._stale_after, 10 * round(limits_cycle_s / params.period_s))
        self.state = laws.initial_state(params)
        self.counters = ControllerCounters()
        self._target: Target | None = None
        self._limits: Limits | None = None
        self._target_age = self._limits_age = 0
        self.last_output: laws.LawOutput | None = None
        # Fail-safe state.
        self.reason: Reason | None = None  # None = normal; else the safe state's latest cause
        self._plausible_in_row = 0
        self._status_seen = False  # the status watchdog runs from the first valid status
        self._missing = 0  # statuses missing since the last valid one
        self._frozen = 0  # of those, repeated counters in a row
        self._status_since_target = False
        self._bus_was_silent = False
        self._tps: TpsVoltages | None = None
        self._tps_fresh = False
        self._tps_missing = 0

    def on_message(self, msg: can.Message) -> list[can.Message]:
        return self.on_batch([msg])

    def on_batch(self, msgs: list[can.Message]) -> list[can.Message]:
        """Take frames received together; answer only the newest status among them.

        A controller that fell behind must not work off a backlog of old statuses (each
        answer would be a period late, and a late command near a barrier can push the
        plate through it): the older ones are counted as skipped.
        """
        newest: _Status | None = None
        batch_fault: Reason | None = None
        receiver = self.receiver
        stats = receiver.stats
        take = self._take
        if self._layout is None:  # the contract's receiver: one result per frame, without a list
            receive = cast(FrameReceiver, receiver).receive
            for msg in msgs:
                lost_before = stats.lost_frames
                received = receive(msg)
                newest, batch_fault = take(received, newest, batch_fault, stats.lost_frames - lost_before)
        else:
            for msg in msgs:
                lost_before = stats.lost_frames
                for received in receiver.receive_all(msg):
                    newest, batch_fault = take(received, newest, batch_fault, stats.lost_frames - lost_before)
        if stats.second_sender:
            raise BusConflictError(stats.second_sender_line("controller"))
        if newest is None:
            return []
        replies = self._control(newest)
        for reply in replies:
            receiver.note_sent(reply)
        return replies

    def _take(
        self, received: Received, newest: _Status | None, batch_fault: Reason | None, lost: int
    ) -> tuple[_Status | None, Reason | None]:
        """Act on one received contract message; the newest status of the batch and its fault so far."""
        outcome, name, reason, v = received
        if outcome != ACCEPTED:
            # One missed status per period, however many bad frames carry its ID: a flood of
            # garbage on 0x110 must not count as ten periods without a status.
            rejected = outcome == REJECTED and name == STATUS
            if rejected and not self._status_since_target:
                self._status_since_target = True
                self._status_missed(frozen=reason == "stale_counter")
            return newest, batch_fault
        assert v is not None  # an accepted message carries its values
        if name == TARGET:
            if self._status_seen and not self._status_since_target:  # a whole period without a status
                self._status_missed(frozen=False)
            self._status_since_target = False
            self._target = parse_target(v)
            self._target_age = 0
        elif name == LIMITS:
            self._limits = parse_limits(v)
            self._limits_age = 0
        elif name == SENSORS:
            sensors = parse_sensors(v)
            self._tps = TpsVoltages(sensors.tps1_v, sensors.tps2_v)
            self._tps_fresh = True
        elif name == STATUS:
            if newest is not None:
                self.counters.skipped_statuses += 1
            self._target_age += 1
            self._limits_age += 1
            fault = self._arrival_fault(lost=lost)
            batch_fault = batch_fault or fault
            newest = _Status(
                parse_measurement(v), self._fresh_target(), self._fresh_limits(),
                self._tps if self._tps_fresh else None, batch_fault,
            )  # fmt: skip
            self._tps_fresh = False
        return newest, batch_fault

    def note_bus_silence(self) -> None:
        """The bus has been silent for ``silence_timeout_s`` (:func:`serve`): the next status finds the node safe.

        Nothing is sent into the silence (the ETB's own command timeout applies 0 V), and a
        run that simply ended leaves no safe-state entry behind.
        """
        self._bus_was_silent = self._status_seen

    # -- the watchdog -----------------------------------------------------------------------
    def _status_missed(self, *, frozen: bool) -> None:
        self._missing += 1
        self._frozen = self._frozen + 1 if frozen else 0
        if self._missing >= self._stale_after:
            self._fault(self._missing_reason())
        elif self.reason is not None:
            self._plausible_in_row = 0  # a period without a status is not a plausible one

    def _missing_reason(self) -> Reason:
        return "status_counter_frozen" if self._frozen >= self._stale_after else "status_missing"

    def _arrival_fault(self, *, lost: int) -> Reason | None:
        """What the arrival of a valid status says: a gap before it, or sensor frames missing with it."""
        self._status_since_target = True
        self._status_seen = True
        gap = max(self._missing, lost)  # a frame rejected, then counted lost by the counter too: once
        fault: Reason | None = None
        if gap >= self._stale_after or self._bus_was_silent:
            fault = self._missing_reason() if self._missing >= self._stale_after else "status_missing"
        self._missing = self._frozen = 0
        self._bus_was_silent = False
        if self._tps is not None:  # sensor frames are checked for from the first one on
            self._tps_missing = 0 if self._tps_fresh else self._tps_missing + 1
            if fault is None and self._tps_missing >= self._stale_after:
                fault = "sensors_missing"
        return fault

    # -- the safe state ---------------------------------------------------------------------
    def _fault(self, reason: Reason) -> None:
        if self.reason is None:
            self.counters.safe_state_entries[reason] = self.counters.safe_state_entries.get(reason, 0) + 1
        self.reason = reason
        self._plausible_in_row = 0

    def _recover(self) -> None:
        self.reason = None
        self._plausible_in_row = 0
        self.counters.recoveries += 1
        self.state = self.state._replace(integral_rad_s=0.0, observer_p=math.nan)

    def _safe_answer(self, measurement: Measurement, ref: Reference | None) -> list[can.Message]:
        assert self.reason is not None
        self.counters.safe(self.reason)
        eta_hat = self.state.eta_hat if math.isfinite(self.state.eta_hat) else 0.0
        z1 = measurement.angle_rad - ref.angle_rad if ref is not None else 0.0
        return self._answer(eta_hat, z1, 0.0, enable=False, volts=0.0)

    def _answer(
        self, eta_hat: float, z1_rad: float, z2_rad_s: float, *, enable: bool, volts: float
    ) -> list[can.Message]:
        code = self._reason_codes[self.reason] if self.reason is not None else 0
        diag = diag_signals(Diag(self._law_code, code, eta_hat, z1_rad, z2_rad_s))
        command = command_signals(enable=enable, voltage_v=volts)
        if self._layout is not None:  # the layout's command frames (it carries no diagnostics of ours)
            return [*self._layout.frames(CONTROLLER_DIAG, diag), *self._layout.frames(COMMAND, command)]
        return [self._diag.encode(diag), self._command.encode(command)]

    # -- control ----------------------------------------------------------------------------
    def _fresh_target(self) -> Target | None:
        return self._target if self._target_age <= self._stale_after + 1 else None

    def _fresh_limits(self) -> Limits | None:
        return self._limits if self._limits_age <= self._limits_stale_after + 1 else None

    def _reference(self, target: Target | None, limits: Limits | None) -> tuple[Reference | None, Reason | None]:
        if target is None:
            return None, "no_fresh_target"
        if limits is None:
            return None, "no_fresh_limits"
        ref = reference_from(target, limits)
        k_a1, k_b1 = laws.error_limits(ref)
        if not (k_a1 > 0 and k_b1 > 0):
            return None, "limits_leave_no_room"
        return ref, None

    def _control(self, status: _Status) -> list[can.Message]:
        self.counters.statuses += 1
        ref, reference_fault = self._reference(status.target, status.limits)
        fault = status.fault or check_status(status.measurement, status.tps, self.params.fail_safe) or reference_fault
        if fault is not None:
            self._fault(fault)
            return self._safe_answer(status.measurement, ref)
        if self.reason is not None:
            self._plausible_in_row += 1
            if self._plausible_in_row < self.params.fail_safe.recovery_statuses:
                return self._safe_answer(status.measurement, ref)
            self._recover()
        assert ref is not None
        out, self.state = laws.step(status.measurement, ref, self.params, self.state, self.params.period_s)
        self.last_output = out
        try:
            frames = self._answer(out.eta_hat, out.z1_rad, out.z2_rad_s, enable=True, volts=out.voltage_v)
        except FrameError:
            self._fault("non_finite_output")
            return self._safe_answer(status.measurement, ref)
        self.counters.commands += 1
        return frames

    def report(self) -> dict[str, Any]:
        return {
            "law": self.params.law,
            "statuses": self.counters.statuses,
            "skipped_statuses": self.counters.skipped_statuses,
            "commands": self.counters.commands,
            "safe_commands": dict(self.counters.safe_commands),
            "fail_safe": {
                "reason": self.reason,  # None = normal at the end of the run
                "entries": dict(self.counters.safe_state_entries),
                "statuses_in_safe_state": sum(self.counters.safe_commands.values()),
                "recoveries": self.counters.recoveries,
            },
            "barrier_exits": self.state.barrier_exits,
            "eta_hat": self.state.eta_hat if math.isfinite(self.state.eta_hat) else None,
            "receive": self.receiver.stats.as_dict(),
        }


def _reason_codes(contract: Contract) -> dict[Reason, int]:
    """Each reason's code, from the DBC's value table of ETC_ControllerDiag.FailSafe (one definition)."""
    signal = contract.message(CONTROLLER_DIAG).get_signal_by_name(DIAG_FAIL_SAFE)
    by_name = {str(name): int(code) for code, name in (signal.choices or {}).items()}
    missing = [reason for reason in REASONS if reason not in by_name]
    if missing or by_name.get("normal") != 0:
        raise ContractError(
            f'the DBC does not fit the code: {CONTROLLER_DIAG}.{DIAG_FAIL_SAFE} needs 0 "normal" and a code for '
            f"each of {', '.join(missing) or 'its reasons'} in its value table"
        )
    return {reason: by_name[reason] for reason in REASONS}


def serve(
    bus: can.BusABC,
    node: ControllerNode,
    stop: threading.Event,
    *,
    idle_timeout_s: float | None = None,
    heartbeat: Heartbeat | None = None,
    sender: PatientSender | None = None,
) -> None:
    """Answer frames on ``bus`` until ``stop`` is set (or ``idle_timeout_s`` of silence once started).

    A silence of the node's ``silence_timeout_s`` is reported to it (:meth:`ControllerNode.note_bus_silence`).
    ``heartbeat`` is touched on every turn of the loop (at least every 50 ms) and removed at the end.
    Replies go through ``sender`` (default: a :class:`PatientSender` of ``bus``): a full transmit
    queue drops a reply and counts it, a bus that refuses everything raises BusSendError.
    """
    # Only the frames the node looks at reach it (kernel filters on SocketCAN): a flood of
    # other IDs would otherwise overflow its socket and its statuses would go unanswered.
    bus.set_filters(node.receiver.can_filters())
    try:
        _serve(bus, node, stop, idle_timeout_s, heartbeat, sender or PatientSender(bus))
    finally:
        if heartbeat is not None:
            heartbeat.close()


def _serve(
    bus: can.BusABC, node: ControllerNode, stop: threading.Event, idle_timeout_s: float | None,
    heartbeat: Heartbeat | None, send: PatientSender,
) -> None:  # fmt: skip
    last_frame_at: float | None = None
    silence_timeout_s = node.params.fail_safe.silence_timeout_s
    while not stop.is_set():
        if heartbeat is not None:
            heartbeat.beat()
        msg = bus.recv(timeout=min(0.05, silence_timeout_s))
        now = time.monotonic()
        if msg is None:
            if last_frame_at is not None and now - last_frame_at > silence_timeout_s:
                node.note_bus_silence()
            if idle_timeout_s is not None and last_frame_at is not None and now - last_frame_at > idle_timeout_s:
                return
            continue
        last_frame_at = now
        batch = [msg]
        while len(batch) < 64 and (more := bus.recv(timeout=0.0)) is not None:  # what else is already queued
            batch.append(more)
        for reply in node.on_batch(batch):
            send(reply)
