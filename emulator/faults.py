"""Fault injection: what real throttle bodies and real buses do when things go wrong.

Faults are declared in the scenario (``faults:``, a list of :class:`FaultSpec`) or switched
at run time over the bus (ETC_RigFaultCommand, when ``rig_control.accept_fault_commands``).
Three groups, each acting where it acts on a real rig:

* **sensor** faults (target ``tps1`` or ``tps2``) change the analog track voltage before
  the ADC: stuck, offset, drift, extra noise, open circuit (0 V), short to the sensor
  supply, and a disagreement (the track reads as if the angle were off by X rad);
* **actuator** faults change the plant's input or parameters, never its equations:
  motor open load (k_t = 0: no torque, no electrical braking, no current), H-bridge
  disabled (0 V applied), supply sag (the saturation limit drops), extra Coulomb friction
  (icing), a load-torque step, and a stuck plate (held where it is, or at an angle);
* **bus** faults (target one of the emulator's messages) change the frames of one
  message: drop, delay by N periods, duplicate, swap with the next, freeze or skip the
  alive counter, corrupt the CRC, stop publishing; every frame acted on is counted.

A fault is in force in control period k iff t_k = k T lies in its window
[start, start + duration) (``duration_s`` omitted: to the end of the run). With a
``trigger`` the window starts at the first period at or after ``start_s`` in which the
trigger holds (e.g. the plate above 0.3 rad). Faults switch at period boundaries.

The functions here are pure (state, input, parameters and time in; result out); the
randomness (noise, drop probability) comes from generators seeded from the scenario seed
and the fault's index, so a run with faults is repeatable bit for bit. :class:`FaultInjector`
keeps the run's bookkeeping (windows as they happened, held values, counts) for the node.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, fields, replace
from typing import TYPE_CHECKING, Any, Literal, cast, get_type_hints

import numpy as np

from dbc.names import COUNTER_SIGNAL, LIMITS, RIG_FAULT_COMMAND, RIG_KIND, RIG_VALUE, SENSORS, STATUS, TARGET
from emulator.model.params import SensorConfig
from emulator.model.plant import PlantModel
from emulator.model.sensors import TpsReading, Track, tps_analog, track_slope_v_per_rad
from etcs_common.config import ConfigError, build, check, param

if TYPE_CHECKING:  # python-can and cantools at run time only where frames are: a scenario's fault list needs neither
    import can
    from cantools.database.can import Message

    from dbc.messages import RigFaultCommand

FaultKind = Literal[
    "tps_stuck", "tps_offset", "tps_drift", "tps_noise", "tps_open_circuit", "tps_short_to_supply",
    "tps_disagreement",
    "motor_open_load", "hbridge_disabled", "supply_sag", "extra_friction", "plate_stuck", "disturbance_torque",
    "bus_drop", "bus_delay", "bus_duplicate", "bus_reorder", "counter_freeze", "counter_skip", "crc_corrupt",
    "stop_publishing",
]  # fmt: skip
FaultGroup = Literal["sensor", "actuator", "bus"]


@dataclass(frozen=True)
class KindInfo:
    """How one fault kind is coded on the bus and which parameter it takes."""

    code: int  # ETC_RigFaultCommand.FaultKind; bit code-1 of ETC_FaultStatus.ActiveFaults
    group: FaultGroup
    parameter: str | None = None  # the FaultSpec field ETC_RigFaultCommand.Value sets
    required: bool = False  # the parameter must be given
    action: str = ""  # bus faults: what is counted ("dropped", ...)


#: Every kind, in the order of the DBC's FaultKind value table.
KINDS: dict[str, KindInfo] = {
    "tps_stuck": KindInfo(1, "sensor", "voltage_v"),
    "tps_offset": KindInfo(2, "sensor", "offset_v", required=True),
    "tps_drift": KindInfo(3, "sensor", "drift_v_per_s", required=True),
    "tps_noise": KindInfo(4, "sensor", "noise_v_rms", required=True),
    "tps_open_circuit": KindInfo(5, "sensor"),
    "tps_short_to_supply": KindInfo(6, "sensor"),
    "tps_disagreement": KindInfo(7, "sensor", "angle_error_rad", required=True),
    "motor_open_load": KindInfo(8, "actuator"),
    "hbridge_disabled": KindInfo(9, "actuator"),
    "supply_sag": KindInfo(10, "actuator", "supply_voltage_v", required=True),
    "extra_friction": KindInfo(11, "actuator", "friction_nm", required=True),
    "plate_stuck": KindInfo(12, "actuator", "angle_rad"),
    "disturbance_torque": KindInfo(13, "actuator", "torque_nm", required=True),
    "bus_drop": KindInfo(14, "bus", "probability", action="dropped"),
    "bus_delay": KindInfo(15, "bus", "periods", required=True, action="delayed"),
    "bus_duplicate": KindInfo(16, "bus", action="duplicated"),
    "bus_reorder": KindInfo(17, "bus", action="reordered"),
    "counter_freeze": KindInfo(18, "bus", action="counter_frozen"),
    "counter_skip": KindInfo(19, "bus", "skip", required=True, action="counter_skipped"),
    "crc_corrupt": KindInfo(20, "bus", action="crc_corrupted"),
    "stop_publishing": KindInfo(21, "bus", action="not_sent"),
}
KIND_BY_CODE = {info.code: kind for kind, info in KINDS.items()}
SENSOR_TARGETS: tuple[Track, ...] = ("tps1", "tps2")
BUS_TARGETS: tuple[str, ...] = (STATUS, SENSORS, TARGET, LIMITS)
#: ETC_RigFaultCommand.FaultTarget codes (the DBC's value table).
TARGET_BY_CODE: dict[int, str] = dict(enumerate(("", *SENSOR_TARGETS, *BUS_TARGETS)))
#: Times closer than this are equal (plant time is tick x period, a float product).
TIME_EPS_S = 1e-9
#: Mixed into every fault's seed, so fault noise never reuses the sensors' own noise stream.
FAULT_SEED_STREAM = 0xFA17


@dataclass(frozen=True, kw_only=True)
class Trigger:
    """Start the fault at the first period (at or after ``start_s``) in which this holds."""

    angle_above_rad: float | None = param(None, ge=-1, le=3, unit="rad", doc="true plate angle above this")
    angle_below_rad: float | None = param(None, ge=-1, le=3, unit="rad", doc="true plate angle below this")

    def validate(self, problems: list[str], source: str, key: str) -> None:
        given = [name for name in ("angle_above_rad", "angle_below_rad") if getattr(self, name) is not None]
        check(problems, len(given) == 1, source, key,
              f"expected exactly one of angle_above_rad, angle_below_rad, but got {len(given)}")  # fmt: skip

    def fires(self, theta_rad: float) -> bool:
        if self.angle_above_rad is not None:
            return theta_rad > self.angle_above_rad
        return self.angle_below_rad is not None and theta_rad < self.angle_below_rad


@dataclass(frozen=True, kw_only=True)
class FaultSpec:
    """One fault: its kind, what it acts on, its window, and the kind's parameter (only that one)."""

    kind: FaultKind = param()
    target: str = param("", doc="tps1/tps2 (sensor faults), a message name (bus faults), none (actuator)")
    start_s: float = param(0.0, ge=0, le=1e6, unit="s")
    duration_s: float | None = param(None, gt=0, le=1e6, unit="s", doc="omitted: to the end of the run")
    trigger: Trigger | None = param(None)
    # The kinds' parameters (KINDS says which kind takes which).
    voltage_v: float | None = param(None, ge=0, le=24, unit="V", doc="tps_stuck; omitted: where it is")
    offset_v: float | None = param(None, ge=-24, le=24, unit="V", doc="tps_offset")
    drift_v_per_s: float | None = param(None, ge=-1000, le=1000, unit="V/s", doc="tps_drift")
    noise_v_rms: float | None = param(None, gt=0, le=5, unit="V", doc="tps_noise, seeded")
    angle_error_rad: float | None = param(None, ge=-3, le=3, unit="rad", doc="tps_disagreement")
    supply_voltage_v: float | None = param(None, ge=0, le=60, unit="V", doc="supply_sag: the supply during it")
    friction_nm: float | None = param(None, gt=0, le=10, unit="N m", doc="extra_friction: added Coulomb friction")
    angle_rad: float | None = param(None, ge=-1, le=3, unit="rad", doc="plate_stuck; omitted: where it is")
    torque_nm: float | None = param(None, ge=-10, le=10, unit="N m", doc="disturbance_torque, positive closes")
    probability: float | None = param(None, gt=0, le=1, doc="bus_drop; omitted: every frame")
    periods: int | None = param(None, ge=1, le=10000, doc="bus_delay, in control periods")
    skip: int | None = param(None, ge=1, le=14, doc="counter_skip: counter values skipped per frame")

    @property
    def info(self) -> KindInfo:
        return KINDS[self.kind]

    def parameters(self) -> dict[str, float | int]:
        """The kind's parameter, if given."""
        name = self.info.parameter
        value = getattr(self, name) if name is not None else None
        return {name: value} if name is not None and value is not None else {}

    def validate(self, problems: list[str], source: str, key: str) -> None:
        info = self.info
        allowed = {"sensor": SENSOR_TARGETS, "bus": BUS_TARGETS, "actuator": ("",)}[info.group]
        if info.group == "actuator":
            check(problems, self.target == "", source, f"{key}.target",
                  f"a '{self.kind}' fault acts on the actuator and takes no target, "
                  f"but got {self.target!r}")  # fmt: skip
        else:
            check(problems, self.target in allowed, source, f"{key}.target",
                  f"expected one of {', '.join(map(repr, allowed))} for a '{self.kind}' fault, "
                  f"but got {self.target!r}")  # fmt: skip
        for name in PARAMETERS:
            given = getattr(self, name) is not None
            if name == info.parameter:
                check(problems, given or not info.required, source, f"{key}.{name}",
                      f"required for a '{self.kind}' fault, but missing")  # fmt: skip
            else:
                takes = f"its parameter is {info.parameter}" if info.parameter else "it takes none"
                check(problems, not given, source, f"{key}.{name}",
                      f"not a parameter of a '{self.kind}' fault ({takes})")  # fmt: skip


#: The kinds' parameter fields of FaultSpec (every field after the window's).
PARAMETERS: tuple[str, ...] = tuple(
    f.name for f in fields(FaultSpec) if f.name not in ("kind", "target", "start_s", "duration_s", "trigger")
)
_INT_PARAMETERS = {
    name for name, hint in get_type_hints(FaultSpec).items() if name in PARAMETERS and hint == int | None
}  # the hints once: get_type_hints evaluates every annotation


@dataclass(frozen=True, kw_only=True)
class RigControl:
    """What the rig accepts over the bus at run time."""

    accept_fault_commands: bool = param(False, doc="obey ETC_RigFaultCommand (else count them as ignored)")


# -- when ------------------------------------------------------------------------------------
def starts(spec: FaultSpec, t: float, theta_rad: float) -> bool:
    """Whether a fault not yet started starts in the period beginning at t (plate at theta)."""
    return t >= spec.start_s - TIME_EPS_S and (spec.trigger is None or spec.trigger.fires(theta_rad))


def window_start(spec: FaultSpec, t: float) -> float:
    """Where the window of a fault starting in the period at t begins: its start, or the trigger's period."""
    return spec.start_s if spec.trigger is None else t


def is_active(spec: FaultSpec, started_s: float | None, t: float) -> bool:
    """Whether a fault whose window began at ``started_s`` (None: not yet) is in force at t.

    The window is [start, start + duration): in force at its start, no longer at its end.
    """
    if started_s is None or t < started_s - TIME_EPS_S:
        return False
    return spec.duration_s is None or t < started_s + spec.duration_s - TIME_EPS_S


def active_mask(kinds: Iterable[str]) -> int:
    """ETC_FaultStatus.ActiveFaults and the trace's faults_active: bit code-1 per kind in force."""
    mask = 0
    for kind in kinds:
        mask |= 1 << (KINDS[kind].code - 1)
    return mask


# -- sensors ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class SensorFault:
    """A sensor fault in force, with what it needs this period."""

    spec: FaultSpec
    elapsed_s: float = 0.0  # since its window began (tps_drift)
    held_v: float = math.nan  # tps_stuck: the voltage the track is stuck at
    noise_v: float = 0.0  # tps_noise: this period's sample


def faulty_tps(analog: TpsReading, faults: Sequence[SensorFault], config: SensorConfig) -> TpsReading:
    """The analog track voltages with the sensor faults applied, in order (before the ADC)."""
    volts = {"tps1": analog.tps1_v, "tps2": analog.tps2_v}
    for fault in faults:
        spec, track = fault.spec, fault.spec.target
        v = volts[track]
        if spec.kind == "tps_stuck":
            v = fault.held_v
        elif spec.kind == "tps_offset":
            v += spec.offset_v or 0.0
        elif spec.kind == "tps_drift":
            v += (spec.drift_v_per_s or 0.0) * fault.elapsed_s
        elif spec.kind == "tps_noise":
            v += fault.noise_v
        elif spec.kind == "tps_open_circuit":
            v = 0.0
        elif spec.kind == "tps_short_to_supply":
            v = config.reference_v
        elif spec.kind == "tps_disagreement":
            v += track_slope_v_per_rad(cast(Track, track), config) * (spec.angle_error_rad or 0.0)
        volts[track] = v
    return TpsReading(volts["tps1"], volts["tps2"])


def track_voltage(track: str, theta_rad: float, config: SensorConfig) -> float:
    """A track's noise-free analog voltage at a plate angle (where a stuck sensor stays)."""
    return tps_analog(theta_rad, config)[SENSOR_TARGETS.index(cast(Track, track))]


# -- actuator --------------------------------------------------------------------------------
def faulty_model(model: PlantModel, faults: Iterable[FaultSpec]) -> PlantModel:
    """The plant model with the actuator faults' parameters: the same equations, other numbers."""
    params, realism = model.params, model.realism
    for spec in faults:
        if spec.kind == "motor_open_load":  # no current: no torque and no back-EMF braking
            params = replace(params, torque_constant_nm_per_a=0.0)
        elif spec.kind == "supply_sag":
            supply = min(
                spec.supply_voltage_v or 0.0, realism.supply_voltage_v if realism.supply_saturation else math.inf
            )
            realism = replace(realism, supply_saturation=True, supply_voltage_v=supply)
        elif spec.kind == "extra_friction":
            params = replace(params, friction_coulomb_nm=params.friction_coulomb_nm + (spec.friction_nm or 0.0))
        elif spec.kind == "disturbance_torque":
            params = replace(params, airflow_torque_nm=params.airflow_torque_nm + (spec.torque_nm or 0.0))
    if params is model.params and realism is model.realism:
        return model
    return replace(model, params=params, realism=realism)


def bridge_voltage(request_v: float, faults: Iterable[FaultSpec]) -> float:
    """What the H-bridge is asked to apply: 0 V while it is disabled, whatever the ECU asks."""
    return 0.0 if any(spec.kind == "hbridge_disabled" for spec in faults) else request_v


# -- bus ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CounterField:
    """Where a message's alive counter sits (from the DBC), to rewrite it and re-sign the frame."""

    start: int
    length: int

    @classmethod
    def of(cls, message: Message) -> CounterField:
        signal = message.get_signal_by_name(COUNTER_SIGNAL)
        if signal.byte_order != "little_endian":
            raise ValueError(f"{message.name}.{COUNTER_SIGNAL}: expected a little-endian signal")
        return cls(signal.start, signal.length)

    def read(self, data: bytes | bytearray) -> int:
        return (int.from_bytes(data, "little") >> self.start) & ((1 << self.length) - 1)

    def write(self, frame: can.Message, counter: int) -> can.Message:
        """A copy of the frame carrying ``counter``, with its CRC recomputed (a valid frame)."""
        mask = ((1 << self.length) - 1) << self.start
        value = int.from_bytes(frame.data, "little") & ~mask | (counter << self.start) & mask
        data = bytearray(value.to_bytes(len(frame.data), "little"))
        from dbc.codec import frame_crc  # loaded with the contract by then: the frame came from its codec

        data[0] = frame_crc(frame.arbitration_id, data)
        return _copy(frame, data)


@dataclass(frozen=True)
class BusFaultState:
    """What a bus fault carries from period to period."""

    held: tuple[tuple[int, can.Message], ...] = ()  # (tick due, frame): delayed, or held for a swap
    frames_seen: int = 0  # frames of the target while in force (counter_skip)
    frozen_counter: int | None = None  # counter_freeze: the counter every frame repeats
    affected: int = 0  # frames acted on (KindInfo.action)


def bus_fault(
    spec: FaultSpec,
    state: BusFaultState,
    frames: Sequence[can.Message],
    tick: int,
    counter: CounterField,
    rng: np.random.Generator,
) -> tuple[list[can.Message], BusFaultState]:
    """One period of a bus fault on its target's frames: the frames that go on the bus instead."""
    kind = spec.kind
    if kind == "bus_delay":
        periods = spec.periods or 1
        queued = (*state.held, *((tick + periods, f) for f in frames))
        due = [f for when, f in queued if when <= tick]
        held = tuple((when, f) for when, f in queued if when > tick)
        return due, replace(state, held=held, affected=state.affected + len(frames))
    if kind == "bus_reorder":
        out: list[can.Message] = []
        held = state.held
        affected = state.affected
        for frame in frames:
            if held:  # the next frame goes first, then the one held back
                out += [frame, held[0][1]]
                held, affected = (), affected + 2
            else:
                held = ((tick, frame),)
        return out, replace(state, held=held, affected=affected)
    out = []
    affected, seen, frozen = state.affected, state.frames_seen, state.frozen_counter
    for frame in frames:
        seen += 1
        if kind == "stop_publishing" or (kind == "bus_drop" and rng.random() < (spec.probability or 1.0)):
            affected += 1
        elif kind == "bus_duplicate":
            out += [frame, _copy(frame, frame.data)]
            affected += 1
        elif kind == "crc_corrupt":
            data = bytearray(frame.data)
            data[0] ^= 0xFF
            out.append(_copy(frame, data))
            affected += 1
        elif kind == "counter_freeze":
            if frozen is None:
                frozen = counter.read(frame.data)  # the first frame is still a good one
                out.append(frame)
            else:
                out.append(counter.write(frame, frozen))
                affected += 1
        elif kind == "counter_skip":
            modulo = 1 << counter.length
            out.append(counter.write(frame, (counter.read(frame.data) + (spec.skip or 1) * seen) % modulo))
            affected += 1
        else:
            out.append(frame)
    return out, replace(state, affected=affected, frames_seen=seen, frozen_counter=frozen)


def release(state: BusFaultState) -> tuple[list[can.Message], BusFaultState]:
    """A bus fault has ended: the frames it still holds go out now, in their order."""
    return [f for _, f in state.held], replace(state, held=())


def _copy(frame: can.Message, data: bytes | bytearray) -> can.Message:
    return type(frame)(
        arbitration_id=frame.arbitration_id, is_extended_id=frame.is_extended_id, data=bytes(data),
        timestamp=frame.timestamp,
    )  # fmt: skip


# -- run-time commands -------------------------------------------------------------------------
def spec_from_command(command: RigFaultCommand, start_s: float) -> FaultSpec:
    """The fault an ETC_RigFaultCommand (Activate = 1) asks for, checked like a scenario's; or ConfigError."""
    kind = KIND_BY_CODE.get(command.kind_code)
    if kind is None:
        raise ConfigError([f"{RIG_FAULT_COMMAND}: key '{RIG_KIND}': expected a fault kind code in 1..{len(KINDS)}, "
                           f"but got {command.kind_code}"])  # fmt: skip
    data: dict[str, Any] = {"kind": kind, "target": TARGET_BY_CODE[command.target_code], "start_s": start_s}
    if command.duration_s is not None:
        data["duration_s"] = command.duration_s
    if command.value is not None:
        name = KINDS[kind].parameter
        if name is None:
            raise ConfigError([f"{RIG_FAULT_COMMAND}: key '{RIG_VALUE}': a '{kind}' fault takes no value, "
                               "but one was given"])  # fmt: skip
        value = command.value
        data[name] = round(value) if name in _INT_PARAMETERS else value
    return build(FaultSpec, data, source=RIG_FAULT_COMMAND)


# -- the run's bookkeeping ---------------------------------------------------------------------
#: Where a fault of the run came from: the scenario file, ETC_RigFaultCommand, the control API (emulator.steering).
FaultSource = Literal["scenario", "bus", "api"]


@dataclass
class FaultRun:
    """One fault during a run: its spec, its window as it happened, and what it did."""

    index: int
    spec: FaultSpec
    source: FaultSource
    rng: np.random.Generator
    started_s: float | None = None  # where its window began (None: not yet)
    ended_s: float | None = None  # where it ended (None: not yet)
    stop_s: float | None = None  # ended early by a rig command, from this time
    held: float = math.nan  # tps_stuck: volts; plate_stuck: rad
    bus: BusFaultState = field(default_factory=BusFaultState)

    @property
    def active(self) -> bool:
        return self.started_s is not None and self.ended_s is None


@dataclass(frozen=True)
class FaultLogEntry:
    """A fault as report.json lists it."""

    kind: str
    target: str | None
    source: str
    start_s: float | None  # None: never started (its trigger never held, or it starts after the run)
    end_s: float | None  # None: still in force at the end of the run (or never started)
    parameters: dict[str, float | int]
    trigger: dict[str, float] | None
    frames: dict[str, int] | None  # bus faults: frames acted on

    def as_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "kind": self.kind, "target": self.target, "source": self.source, "start_s": self.start_s,
            "end_s": self.end_s, "parameters": self.parameters, "trigger": self.trigger,
        }  # fmt: skip
        if self.frames is not None:
            out["frames"] = self.frames
        return out


def _rounded(t: float | None) -> float | None:
    """A time for the report: 0.3 + 0.15 is 0.45 there, not 0.44999999999999996."""
    return None if t is None else round(t, 9)


#: ETC_FaultStatus.LastRigCommand codes.
RIG_COMMAND_RESULTS = {"none": 0, "applied": 1, "ignored": 2, "refused": 3}
#: Reasons kept for refused rig commands (the count goes on).
_REFUSALS_KEPT = 10


class FaultInjector:
    """The faults of one run: which are in force each period, and what they did.

    :meth:`update` is called once per period, before anything of that period is published
    or integrated; the other methods apply the faults in force then.
    """

    def __init__(
        self, specs: Sequence[FaultSpec], *, seed: int, rig_control: RigControl, counters: Mapping[str, CounterField]
    ) -> None:
        self._seed = seed
        self._rig_control = rig_control
        self._counters = dict(counters)
        self.runs: list[FaultRun] = []
        for spec in specs:
            self._add(spec, "scenario")
        self.active: tuple[FaultRun, ...] = ()
        self.mask = 0
        self._models: dict[tuple[int, ...], PlantModel] = {}
        self.rig_commands = {"applied": 0, "ignored": 0, "refused": 0}
        self.refusals: list[str] = []
        self.last_rig_command = RIG_COMMAND_RESULTS["none"]

    def _add(self, spec: FaultSpec, source: FaultSource) -> int:
        index = len(self.runs)
        rng = np.random.default_rng([self._seed, FAULT_SEED_STREAM, index])
        self.runs.append(FaultRun(index, spec, source, rng))
        return index

    def inject(self, spec: FaultSpec) -> int:
        """A fault the control API injects (checked already), in force from its ``start_s``; its index.

        Its noise is seeded from its index like a scenario fault's, so the same fault at the same
        place of a scenario's list (emulator.steering's replay) draws the same numbers.
        """
        return self._add(spec, "api")

    def stop(self, index: int, t: float) -> None:
        """End fault ``index`` from plant time t on (as a rig command's clear does; a no-op once it ended)."""
        run = self.runs[index]
        if run.ended_s is None:
            run.stop_s = t if run.stop_s is None else min(run.stop_s, t)

    @property
    def declared(self) -> bool:
        """Whether any fault exists (else every transform is skipped: the no-fault path stays as it was)."""
        return bool(self.runs)

    # -- per period ------------------------------------------------------------------------
    def update(self, t: float, theta_rad: float, sensors: SensorConfig) -> None:
        """Start and end faults for the period beginning at t (plate at theta)."""
        if not self.runs:  # none declared or injected yet: nothing in force (active and mask stay as made)
            return
        for run in self.runs:
            if run.started_s is None and run.ended_s is None and starts(run.spec, t, theta_rad):
                run.started_s = window_start(run.spec, t)
                run.held = self._held_value(run.spec, theta_rad, sensors)
            if run.active and run.started_s is not None:
                if run.stop_s is not None and t >= run.stop_s - TIME_EPS_S:
                    run.ended_s = run.stop_s
                elif not is_active(run.spec, run.started_s, t):
                    run.ended_s = run.started_s + (run.spec.duration_s or 0.0)
        self.active = tuple(run for run in self.runs if run.active)
        self.mask = active_mask(run.spec.kind for run in self.active)

    @staticmethod
    def _held_value(spec: FaultSpec, theta_rad: float, sensors: SensorConfig) -> float:
        if spec.kind == "tps_stuck":
            return spec.voltage_v if spec.voltage_v is not None else track_voltage(spec.target, theta_rad, sensors)
        if spec.kind == "plate_stuck":
            return spec.angle_rad if spec.angle_rad is not None else theta_rad
        return math.nan

    def _in_force(self, group: FaultGroup) -> list[FaultRun]:
        return [run for run in self.active if run.spec.info.group == group]

    # -- sensors ---------------------------------------------------------------------------
    def sensors(self, analog: TpsReading, t: float, config: SensorConfig) -> TpsReading:
        faults = [
            SensorFault(
                run.spec, elapsed_s=t - (run.started_s or 0.0), held_v=run.held,
                noise_v=float(run.rng.normal(0.0, run.spec.noise_v_rms)) if run.spec.noise_v_rms else 0.0,
            )
            for run in self._in_force("sensor")
        ]  # fmt: skip
        return faulty_tps(analog, faults, config) if faults else analog

    # -- actuator --------------------------------------------------------------------------
    def model(self, base: PlantModel) -> PlantModel:
        """The plant model in force this period (built once per set of actuator faults)."""
        runs = self._in_force("actuator")
        if not runs:
            return base
        key = tuple(run.index for run in runs)
        if key not in self._models:
            self._models[key] = faulty_model(base, (run.spec for run in runs))
        return self._models[key]

    def bridge_voltage(self, request_v: float) -> float:
        return bridge_voltage(request_v, (run.spec for run in self.active))

    @property
    def open_load(self) -> bool:
        return any(run.spec.kind == "motor_open_load" for run in self.active)

    @property
    def stuck_angle_rad(self) -> float | None:
        held = [run.held for run in self.active if run.spec.kind == "plate_stuck"]
        return held[0] if held else None

    # -- bus -------------------------------------------------------------------------------
    def frames(self, name: str, frames: list[can.Message], tick: int) -> list[can.Message]:
        """This period's frames of message ``name`` as they go on the bus."""
        out = frames
        for run in self.runs:
            if run.spec.target != name or run.spec.info.group != "bus":
                continue
            if run.active:
                out, run.bus = bus_fault(run.spec, run.bus, out, tick, self._counters[name], run.rng)
            elif run.bus.held:
                released, run.bus = release(run.bus)
                out = [*released, *out]
        return out

    # -- rig commands ----------------------------------------------------------------------
    def command(self, command: RigFaultCommand, next_period_s: float) -> str:
        """Obey (or not) an ETC_RigFaultCommand; it takes effect at ``next_period_s``. Returns the result."""
        if not self._rig_control.accept_fault_commands:
            result = "ignored"
        elif command.activate:
            try:
                self._add(spec_from_command(command, next_period_s), "bus")
                result = "applied"
            except ConfigError as exc:
                result = "refused"
                if len(self.refusals) < _REFUSALS_KEPT:
                    self.refusals.append(f"t = {next_period_s:.6g} s: {'; '.join(exc.problems)}")
        else:
            kind = KIND_BY_CODE.get(command.kind_code)
            target = TARGET_BY_CODE[command.target_code]
            for run in self.runs:
                if run.active and (kind is None or (run.spec.kind == kind and run.spec.target == target)):
                    run.stop_s = next_period_s if run.stop_s is None else min(run.stop_s, next_period_s)
            result = "applied"
        self.rig_commands[result] += 1
        self.last_rig_command = RIG_COMMAND_RESULTS[result]
        return result

    # -- the log ---------------------------------------------------------------------------
    def log(self) -> tuple[FaultLogEntry, ...]:
        entries = []
        for run in self.runs:
            spec = run.spec
            parameters = spec.parameters()
            if not math.isnan(run.held) and spec.info.parameter is not None:
                parameters[spec.info.parameter] = run.held  # where a stuck sensor or plate was held
            trigger = {k: v for k, v in vars(spec.trigger).items() if v is not None} if spec.trigger else None
            entries.append(
                FaultLogEntry(
                    kind=spec.kind, target=spec.target or None, source=run.source, start_s=_rounded(run.started_s),
                    end_s=_rounded(run.ended_s), parameters=parameters, trigger=trigger,
                    frames={spec.info.action: run.bus.affected} if spec.info.group == "bus" else None,
                )
            )  # fmt: skip
        return tuple(entries)


__all__ = [
    "KINDS",
    "FaultInjector",
    "FaultKind",
    "FaultLogEntry",
    "FaultSpec",
    "RigControl",
    "Trigger",
    "active_mask",
    "bus_fault",
    "faulty_model",
    "faulty_tps",
    "is_active",
]  # fmt: skip
