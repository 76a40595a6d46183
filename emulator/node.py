"""The throttle-body node: the plant and the scenario player behind the bus contract.

The node never opens a bus and never reads a clock. A clock object (:mod:`emulator.clocks`)
drives it: it hands every received frame to :meth:`EmulatorNode.handle` with the frame's
arrival time inside the current control period, and calls :meth:`EmulatorNode.advance`
once per period. ``send`` is any callable that puts a frame on the bus.

Per period k (plant time t_k = k T, an integer tick, never a running sum):

1. :meth:`publish` sends ETC_Limits (every 10 ms and whenever a value changed),
   ETC_Target, ETC_Sensors, then ETC_Status: the status goes last because it is the
   ECU's trigger, so the reference of period k is already there when the ECU computes.
2. Commands arrive; each valid one is queued with its arrival offset inside the period.
   A clock may say that a command answers no status (lock-step: it was sent before the
   status of this period went out): it is counted as stale and never applied.
3. :meth:`advance` integrates [t_k, t_k+1] in ``substeps`` RK4 steps, switching to each
   queued command at the sub-step it arrived in, in arrival order (zero-order hold in
   between). With no valid command for ``command_timeout_s`` of plant time it applies
   0 V and raises CommandTimeout, so the return spring takes the plate to limp-home.

Injected faults (:mod:`emulator.faults`) are switched at the start of each period, before
anything of it is published or integrated: sensor faults change the TPS voltages before
the ADC, actuator faults the plant's input and parameters, bus faults the frames of their
message (ETC_FaultStatus, the rig's report of them, is never faulted). With no fault
declared or commanded, every frame and every number is what it was without them.

A run can end early with an :class:`Abort`: the plant state became non-finite, or a
second node in the emulator's role is on the bus (two rigs on one channel corrupt each
other's loops silently otherwise).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import can
import numpy as np

from dbc.contract import (
    ACCEPTED,
    COMMAND,
    CONTROLLER_DIAG,
    FAULT_STATUS,
    LIMITS,
    REJECTED,
    RIG_FAULT_COMMAND,
    SENSORS,
    STATUS,
    TARGET,
    Contract,
    FrameReceiver,
    Received,
)  # fmt: skip
from dbc.layout import LayoutReceiver
from dbc.mapping import BusMapping
from dbc.messages import (
    COMMAND_ENABLE,
    COMMAND_VOLTAGE,
    FaultStatus,
    Sensors,
    Status,
    commanded_voltage,
    fault_status_signals,
    limits_signals,
    parse_diag,
    parse_rig_fault_command,
    sensors_signals,
    status_signals,
    target_signals,
)  # fmt: skip
from emulator.answers import AnswerRecorder
from emulator.bus_port import PLANT_TIME_EPOCH_S, BusPort, Send
from emulator.faults import KIND_BY_CODE, RIG_COMMAND_RESULTS, CounterField, FaultInjector
from emulator.model.fmu import FmuError, FmuPlantModel
from emulator.model.params import SensorConfig
from emulator.model.period import PeriodIntegrator, period_requests, period_switches
from emulator.model.plant import motor_current_a, on_end_stop
from emulator.model.sensors import tps_adc, tps_analog
from emulator.scenario import Phase, Scenario, first_tick_at
from emulator.steering import Action, Steering
from emulator.trace import EventMark, Trace, TraceRecorder, TraceRow
from etcs_common.errors import EXIT_BAD_INPUT, Abort, ConfigError
from etcs_common.signals import Reference

#: The refusals of rig fault commands a run keeps (emulator.faults keeps as many of its own).
_REFUSALS_KEPT = 10
#: A command's timestamp is compared with the status time only when the two clocks agree
#: this closely (a hardware adapter may stamp frames on a clock of its own).
TIMESTAMP_TRUST_S = 60.0


@dataclass
class ImpactStats:
    count: int = 0
    peak_speed_rad_s: float = 0.0

    def add(self, speed_rad_s: float) -> None:
        if speed_rad_s > 0:
            self.count += 1
            self.peak_speed_rad_s = max(self.peak_speed_rad_s, speed_rad_s)


@dataclass
class CommandState:
    """The command in force and the ones waiting for their sub-step in this period."""

    voltage_v: float = 0.0
    last_valid_substep: int | None = None  # plant time of the last valid command, in sub-steps
    pending: list[tuple[float, float]] = field(default_factory=list)  # (offset in period [s], volts), arrival order
    rejected_since_status: bool = False


@dataclass
class EcuDiagnostics:
    """What the ECU last said of itself in ETC_ControllerDiag; NaN until it says anything (the trace's columns)."""

    eta_hat: float = math.nan
    fail_safe_code: float = math.nan  # the ECU's fail-safe reason code (0 = normal)
    z2_rad_s: float = math.nan  # the ECU's virtual error

    def take(self, values: dict[str, float]) -> None:
        """Keep one ETC_ControllerDiag's values."""
        diag = parse_diag(values)
        self.eta_hat, self.fail_safe_code, self.z2_rad_s = diag.eta_hat, diag.fail_safe_code, diag.virtual_error_rad_s


class FaultSwitch:
    """The run's injected faults (:mod:`emulator.faults`) in time: switched once per period, commanded by the rig."""

    def __init__(self, injector: FaultInjector, period_s: float, accepts_commands: bool,
                 refused_kinds: Mapping[str, str] | None = None) -> None:  # fmt: skip
        """``refused_kinds``: fault kinds the plant cannot take (an FMU's: emulator.scenario), and why."""
        self.injector = injector
        self._period_s = period_s
        self._accepts_commands = accepts_commands
        self._refused_kinds = refused_kinds or {}
        self._tick = -1

    def at(self, tick: int, t_s: float, theta_rad: float, sensors: SensorConfig) -> FaultInjector:
        """The faults in force in period ``tick`` (starting at ``t_s``), switched on its first call."""
        if self._tick != tick:
            self.injector.update(t_s, theta_rad, sensors)
            self._tick = tick
        return self.injector

    def rig_status(self) -> FaultStatus:
        """ETC_FaultStatus: what the rig accepts, its last command's result, the faults active."""
        faults = self.injector
        return FaultStatus(self._accepts_commands, faults.last_rig_command, faults.mask, len(faults.active))

    def command(self, values: dict[str, float], tick: int) -> None:
        """An ETC_RigFaultCommand received in period ``tick``: in force from the next (this one went out already)."""
        command, start_s = parse_rig_fault_command(values), (tick + 1) * self._period_s
        why = self._refused_kinds.get(KIND_BY_CODE.get(command.kind_code, ""))
        if why is not None and command.activate and self._accepts_commands:  # refused as the injector refuses one
            faults = self.injector
            faults.rig_commands["refused"] += 1
            faults.last_rig_command = RIG_COMMAND_RESULTS["refused"]
            if len(faults.refusals) < _REFUSALS_KEPT:
                faults.refusals.append(f"t = {start_s:.6g} s: {why}")
            return
        self.injector.command(command, start_s)


class Captures(Protocol):
    """The control API's extra logs (``emulator.runner``): a problem line, or None, when one cannot start."""

    def start(self, name: str) -> str | None: ...

    def stop(self, name: str) -> None: ...


#: Writes an event into the bus log as a comment (text, the frames' time stamp), where the format has comments.
EventSink = Callable[[str, float], None]


class EmulatorNode:
    """Plant + scenario player; frames in through :meth:`handle`, out through ``send``.

    The façade the clocks drive. Its collaborators, one job each: :class:`BusPort` (frames
    out and in), :class:`FaultSwitch` (the injected faults in time), :class:`EcuDiagnostics`
    (what ETC_ControllerDiag said), :class:`TraceRecorder` and :class:`AnswerRecorder`
    (the trace and the ECU's answers). The node itself holds the plant state, the commands
    and the scenario's reference.
    """

    def __init__(
        self,
        scenario: Scenario,
        contract: Contract,
        send: Send,
        *,
        listeners: Sequence[Callable[[can.Message], Any]] = (),
        plant_timestamps: bool = False,
        wall_time: Callable[[], float] | None = None,
        integrator: PeriodIntegrator | None = None,
        layout: BusMapping | None = None,
        steering: Steering | None = None,
        captures: Captures | None = None,
        on_event: EventSink | None = None,
    ) -> None:
        """``layout``: the bus layout to speak (a mapping, :mod:`dbc.layout`); None: the built-in contract's.

        ``steering``: the control API's actions, taken at the start of each period (:mod:`emulator.steering`);
        ``captures`` starts and stops its extra logs; ``on_event`` writes each event mark into the bus log.
        """
        self.scenario = scenario
        #: Advances the plant one period (compiled when numba runs; ``PeriodIntegrator(reference=True)``: pure Python).
        self.integrator = integrator if integrator is not None else PeriodIntegrator()
        self.model = scenario.plant_model()
        if layout is not None:
            check_layout_fits(scenario, layout)
        self._rng = np.random.default_rng(scenario.seed)
        counters = {name: CounterField.of(contract.message(name)) for name in (STATUS, SENSORS, TARGET, LIMITS)}
        injector = FaultInjector(scenario.faults, seed=scenario.seed, rig_control=scenario.rig_control,
                                 counters=counters)  # fmt: skip
        self._faults = FaultSwitch(injector, scenario.control_period_s, scenario.rig_control.accept_fault_commands,
                                   scenario.refused_fault_kinds())  # fmt: skip
        self.bus = BusPort(
            contract, scenario.control_period_s, send, injector, counters, refused=self._refused,
            second_sender=self._second_sender, listeners=listeners, plant_timestamps=plant_timestamps,
            wall_time=wall_time, layout=layout,
        )  # fmt: skip
        self.tick = 0
        self.theta = scenario.initial_state.theta_rad
        self.omega = scenario.initial_state.omega_rad_s
        self.command = CommandState()
        self.timeout_active = False
        self.saturated = False
        self.applied_v = 0.0
        self.impacts = ImpactStats()
        self.diag = EcuDiagnostics()
        self.commands_this_period = 0
        self.rejected_this_period = 0  # commands rejected (CRC, counter, length, range) that answered the status
        self.stale_commands = 0  # valid commands that answered no status (never applied)
        #: What the ECU answered, period by period (:mod:`emulator.answers`).
        self.answers = AnswerRecorder()
        self.abort: Abort | None = None
        self._published_tick = -1
        self._published_late = False
        self.recorder = TraceRecorder()
        self._reference_tick = -1
        self._reference = scenario.reference(0.0)
        # The steering (None: the run is the scenario's, and costs nothing more than this None).
        self._steering = steering
        self._captures = captures
        self._on_event = on_event
        self._manual: Phase | None = None  # the API's stimulus in force
        self._api_faults: dict[int, int] = {}  # an API fault's id -> its index in the injector
        #: The run's event marks, in order (the trace's ``event`` column, report.json's ``events``).
        self.marks: list[EventMark] = []
        self._scenario_events: dict[int, list[str]] = {}
        for event in scenario.events:
            self._scenario_events.setdefault(first_tick_at(event.start_s, scenario.control_period_s), []).append(
                event.label
            )
        self._period_started = -1
        self._period_hooks = steering is not None or bool(self._scenario_events)  # one test per period

    # -- what the runner and the tests read of the collaborators -----------------------
    @property
    def faults(self) -> FaultInjector:
        return self._faults.injector

    @property
    def receiver(self) -> FrameReceiver | LayoutReceiver:
        return self.bus.receiver

    @property
    def frames_sent(self) -> int:
        return self.bus.frames_sent

    @property
    def awaits_answer(self) -> bool:
        """Whether a status the ECU can accept (right CRC, fresh counter) went out this period."""
        return self.bus.awaits_answer

    # -- time ---------------------------------------------------------------------------
    @property
    def t(self) -> float:
        return self.tick * self.scenario.control_period_s

    @property
    def finished(self) -> bool:
        return self.tick >= self.scenario.ticks

    def _faults_now(self) -> FaultInjector:
        """The faults in force in this tick's period, switched once per tick."""
        return self._faults.at(self.tick, self.t, self.theta, self.model.realism.sensors)

    def _reference_now(self) -> Reference:
        """The scenario's reference at this tick, evaluated once per tick."""
        if self._reference_tick != self.tick:
            self._reference = self._reference_at(self.t)
            self._reference_tick = self.tick
        return self._reference

    def _reference_at(self, t: float) -> Reference:
        """The API's stimulus while one is in force, else the scenario's reference."""
        if self._manual is not None:
            return self._manual.own_reference(t)
        return self.scenario.reference(t)

    # -- the start of a period: scenario events, steering -----------------------------------
    def _start_period(self) -> None:
        """Mark the scenario's events of this tick and take the steering's actions (once per tick)."""
        if self._period_started == self.tick:
            return
        self._period_started = self.tick
        for label in self._scenario_events.get(self.tick, ()):
            self._mark(label, "scenario")
        if self._steering is not None and not self.finished:  # the run's end starts no period
            for action in self._steering.at_period(self.tick):
                self._apply(action)

    def _apply(self, action: Action) -> None:
        """One steering action, at the start of this tick's period (before anything of it is sent)."""
        kind, t = action.kind, self.t
        if kind == "stimulus" and action.stimulus is not None:
            self._manual = action.stimulus.as_phase()
        elif kind == "clear_stimulus":
            self._manual = None
        elif kind == "fault" and action.fault is not None:
            self._api_faults[action.id] = self.faults.inject(replace(action.fault, start_s=t))
        elif kind == "clear_fault":
            for fault_id in action.fault_ids:
                self.faults.stop(self._api_faults[fault_id], t)
        elif kind == "mark":
            self._mark(action.label, "api")
        elif kind in ("capture_start", "capture_stop"):
            problem = "the run has no captures folder" if self._captures is None else None
            if self._captures is not None:
                if kind == "capture_start":
                    problem = self._captures.start(action.name)
                else:
                    self._captures.stop(action.name)
            if problem is not None and self._steering is not None:
                self._steering.refused(action, problem)

    def _mark(self, label: str, source: str) -> None:
        mark = EventMark(len(self.marks) + 1, label, self.tick, self.t, source)
        self.marks.append(mark)
        if self._on_event is not None:
            self._on_event(f"etcs event {mark.id}: {label}", self.bus.stamp(self.tick))

    def trace(self) -> Trace:
        """The trace so far, with the run's event marks."""
        return self.recorder.trace(self.marks)

    # -- bus side -----------------------------------------------------------------------
    def _refused(self, reason: str) -> None:
        self.abort = Abort(reason, EXIT_BAD_INPUT)

    def _second_sender(self, line: str) -> None:
        if self.abort is None:
            self.abort = Abort(line, EXIT_BAD_INPUT)

    def publish(self, *, late: bool = False) -> None:
        """Send this period's frames (the status last: it triggers the ECU).

        ``late``: the clock publishes this period's status late (real time, a loaded machine):
        noted in the ECU's answer record, where it excuses the ECU.
        """
        self._published_late = late
        if self._period_hooks:
            self._start_period()
        faults = self._faults_now()
        ref = self._reference_now()
        bus, tick = self.bus, self.tick
        bus.new_period()
        rig = self._faults.rig_status()
        if bus.due(FAULT_STATUS, rig, tick):  # its fields are bools and ints: equal as the raw values are
            for frame in bus.frames(FAULT_STATUS, fault_status_signals(rig)):  # never faulted: the rig's own
                bus.emit(frame, tick)
        if bus.due(LIMITS, bus.limits_raw(ref), tick):
            bus.send(LIMITS, limits_signals(ref), tick)
        bus.send(TARGET, target_signals(ref), tick)
        sensors = self.model.realism.sensors
        analog = tps_analog(self.theta, sensors, self._rng)
        tps = tps_adc(faults.sensors(analog, self.t, sensors) if faults.declared else analog, sensors)
        current = 0.0 if faults.open_load else self._motor_current()
        bus.send(SENSORS, sensors_signals(Sensors(tps.tps1_v, tps.tps2_v, current)), tick)
        status = Status(
            self.theta, self.omega, self.applied_v, command_timeout=self.timeout_active,
            supply_saturated=self.saturated, end_stop_contact=on_end_stop(self.theta, self.model.realism),
            command_rejected=self.command.rejected_since_status,
        )  # fmt: skip
        bus.send(STATUS, status_signals(status), tick)
        self.command.rejected_since_status = False
        self.commands_this_period = self.rejected_this_period = 0
        self._published_tick = self.tick

    def _motor_current(self) -> float:
        """ETC_Sensors' current: an FMU plant's output when it has one (emulator.model.fmu), else from the params."""
        model = self.model
        if isinstance(model, FmuPlantModel):
            try:
                return model.motor_current_a(self.applied_v, self.omega, self.theta, self.t)
            except FmuError as error:
                self.abort = self.abort or Abort(str(error), EXIT_BAD_INPUT)
                return 0.0  # this frame still goes out (a NaN would not encode); the run stops after it
        return motor_current_a(self.applied_v, self.omega, model.params)

    @property
    def answers_this_period(self) -> int:
        """Commands that answered this period's status, valid or rejected: a rejected one answers it too."""
        return self.commands_this_period + self.rejected_this_period

    def handle(self, msg: can.Message, offset_s: float = 0.0, *, not_before: float | None = None,
               latency_s: float | None = None) -> bool:  # fmt: skip
        """Take one received frame; True if it was a valid command, queued for this period.

        ``not_before`` (wall time, the clock's business): a valid command sent before it
        answers an earlier status, so it is counted in ``stale_commands`` and dropped;
        ``math.inf`` drops every command (no status is waiting for an answer).
        ``latency_s``: how long after the status it came (None: ``offset_s``, the status
        going out at the period's start), for the ECU's answer record.
        """
        stale = not_before is not None and _sent_before(msg.timestamp, not_before)
        results = self.bus.receive(msg, self.tick, offset_s)
        valid = False
        latency = offset_s if latency_s is None else latency_s
        for received in results:
            valid = self._take(received, offset_s, stale, latency) or valid
        return valid

    def _take(self, received: Received, offset_s: float, stale: bool, latency_s: float) -> bool:
        """Act on one received contract message; True if it was a valid command, queued for this period."""
        outcome, message, _, values = received
        if outcome != ACCEPTED:
            if outcome == REJECTED and message == COMMAND:
                self.command.rejected_since_status = True
                if stale:
                    self.answers.note_early()
                else:  # it answers the status: lock-step advances on it, the timeout rule does the rest
                    self.rejected_this_period += 1
                    self.answers.note_answer(rejected=True, latency_s=latency_s)
            return False
        assert values is not None  # an accepted message carries its values
        if message == CONTROLLER_DIAG:
            self.diag.take(values)
            return False
        if message == RIG_FAULT_COMMAND:
            self._faults.command(values, self.tick)
            return False
        if message != COMMAND:
            return False  # a frame of a mapped layout that completed no contract message yet
        if stale:
            self.stale_commands += 1
            self.answers.note_early()
            return False
        self.answers.note_answer(rejected=False, latency_s=latency_s, enable=values[COMMAND_ENABLE],
                                 request_v=values[COMMAND_VOLTAGE])  # fmt: skip
        voltage = commanded_voltage(values)
        self.command.pending.append((min(max(offset_s, 0.0), self.scenario.control_period_s), voltage))
        self.commands_this_period += 1
        return True

    # -- plant side ---------------------------------------------------------------------
    def advance(self) -> None:
        """Integrate one control period with the commands received in it; record a row."""
        sc = self.scenario
        faults = self._faults_now()
        h, n = sc.step_s, sc.substeps
        t0 = self.t
        ref = self._reference_now()
        theta0, omega0 = self.theta, self.omega
        command = self.command
        switches = period_switches(command.pending, h)
        command.pending = []
        asked = period_requests(
            switches, command.voltage_v, command.last_valid_substep, first_substep=self.tick * n, substeps=n,
            timeout_substeps=round(sc.command_timeout_s / h),
        )  # fmt: skip
        command.voltage_v, command.last_valid_substep = asked.voltage_v, asked.last_valid_substep
        bridge = [faults.bridge_voltage(v) for v in asked.request_v] if faults.active else asked.request_v
        try:
            period = self.integrator(t0, h, theta0, omega0, bridge, faults.model(self.model), faults.stuck_angle_rad)
        except FmuError as error:  # the FMU plant failed: the run stops, with the rows so far (docs/fmu.md)
            self.abort = Abort(str(error), EXIT_BAD_INPUT)
            return  # finish() records the row of this tick, as for a non-finite state
        for speed in period.impact_speeds:
            self.impacts.add(speed)
        self.timeout_active = asked.timed_out[-1]
        theta, omega = period.theta_rad, period.omega_rad_s
        if not (math.isfinite(theta) and math.isfinite(omega)):
            # Keep the last finite state (it is what the trace and the bus end with).
            self.abort = Abort.plant_diverged(t0, sc.control_period_s, theta, omega)
            return  # finish() records the row of this tick, with the last finite state
        # The row: the state at t_k and what was in force at the period's last sub-step (emulator.model.period).
        self.recorder.append(TraceRow.at(
            t0, theta0, omega0, ref, u_request=asked.request_v[-1], u_applied=period.applied_last_v,
            z1=theta0 - ref.angle_rad, z2=self.diag.z2_rad_s, eta_hat=self.diag.eta_hat,
            command_timeout=self.timeout_active,
            end_stop_contact=on_end_stop(theta0, self.model.realism),
            impact_speed=max(period.impact_speeds, default=0.0), faults_active=faults.mask,
            ecu_fail_safe=self.diag.fail_safe_code,
        ))  # fmt: skip
        if self._steering is not None:
            self._publish_state(t0, theta0, omega0, ref, asked.request_v[-1], period.applied_last_v, faults.mask)
        self.answers.close(t0, status_fresh=self.bus.awaits_answer, rig_fault=self._published_late)
        self.theta, self.omega = theta, omega
        self.applied_v = period.applied_last_v
        self.saturated = period.saturated
        self.tick += 1

    def _publish_state(self, t0: float, theta: float, omega: float, ref: Reference, request_v: float,
                       applied_v: float, mask: int) -> None:  # fmt: skip
        """The period's row for the control API's state (a dict of numbers; NaN, JSON's null, as None)."""
        assert self._steering is not None
        fail_safe = self.diag.fail_safe_code
        self._steering.publish({
            "tick": self.tick, "t_s": t0, "theta_rad": theta, "omega_rad_s": omega, "u_request_v": request_v,
            "u_applied_v": applied_v, "target_rad": ref.angle_rad, "bound_low_rad": ref.bound_low_rad,
            "bound_high_rad": ref.bound_high_rad, "envelope_low_rad": ref.envelope_low_rad,
            "envelope_high_rad": ref.envelope_high_rad, "z1_rad": theta - ref.angle_rad, "faults_active": mask,
            "ecu_fail_safe": None if math.isnan(fail_safe) else fail_safe, "command_timeout": self.timeout_active,
        })  # fmt: skip

    def finish(self) -> None:
        """Publish and record the state at the end of the run (the trace's last row).

        The final state goes on the bus too, so a log of the run holds every row of the
        trace; an answer to it is not waited for.
        """
        if self._published_tick != self.tick:
            self.publish()
        faults = self._faults_now()
        ref = self._reference_at(self.t)
        self.recorder.append(TraceRow.at(
            self.t, self.theta, self.omega, ref, u_request=self.command.voltage_v, u_applied=self.applied_v,
            z1=self.theta - ref.angle_rad, z2=self.diag.z2_rad_s, eta_hat=self.diag.eta_hat,
            command_timeout=self.timeout_active, end_stop_contact=on_end_stop(self.theta, self.model.realism),
            impact_speed=0.0, faults_active=faults.mask, ecu_fail_safe=self.diag.fail_safe_code,
        ))  # fmt: skip


def status_cycle_note(scenario: Scenario, contract: Contract) -> str:
    """"" when the scenario's control period is ETC_Status's GenMsgCycleTime in the DBC, else the one line saying not.

    The control period is the scenario's ``control_period_s``, stated once (the ECU takes it
    too: :func:`controller.params.load_controller_params`). The DBC's cycle time is the
    contract's nominal period, 1 ms: a scenario may run at another (the VM's at 25 Hz), and
    ETC_Status then goes out once a control period, not at the DBC's cycle. So a mismatch is
    a note, not an error (docs/contract.md); a DBC without the cycle time states none.
    """
    cycle_s, period_s = contract.cycle_time_s(STATUS), scenario.control_period_s
    if cycle_s <= 0 or math.isclose(cycle_s, period_s, rel_tol=1e-9):
        return ""
    return (f"scenario '{scenario.name}' runs at a control period of {period_s * 1e3:g} ms, the DBC's nominal "
            f"{STATUS} cycle is {cycle_s * 1e3:g} ms (GenMsgCycleTime): {STATUS} goes out every {period_s * 1e3:g} ms")


def check_layout_fits(scenario: Scenario, layout: BusMapping) -> None:
    """Refuse what a mapped layout cannot carry: faults on the built-in messages' frames, rig fault commands."""
    problems = [
        f"scenario faults[{i}]: {spec.kind} acts on {spec.target}'s frames, a message of the built-in layout; "
        f"with the layout of {layout.path.name}, only sensor, actuator and plant faults apply"
        for i, spec in enumerate(scenario.faults) if spec.info.group == "bus"
    ]  # fmt: skip
    if scenario.rig_control.accept_fault_commands:
        problems.append(f"scenario rig_control.accept_fault_commands: ETC_RigFaultCommand is a message of the "
                        f"built-in layout, not of {layout.path.name}'s: set it to false")  # fmt: skip
    if problems:
        raise ConfigError(problems)


def _sent_before(timestamp: float, not_before: float) -> bool:
    """Whether a frame stamped ``timestamp`` was sent before wall time ``not_before``."""
    if math.isinf(not_before):
        return True
    return 0.0 < timestamp < not_before and not_before - timestamp < TIMESTAMP_TRUST_S


# PLANT_TIME_EPOCH_S and Send live with the bus port; readers import them from here too.
__all__ = ["PLANT_TIME_EPOCH_S", "Abort", "EmulatorNode", "Send", "check_layout_fits", "status_cycle_note"]
