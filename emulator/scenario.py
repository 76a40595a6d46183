"""Scenarios: what the rest of the car asks of the throttle, and which plant it is.

A scenario file holds the plant (profile, parameter overrides, realism), the initial
state, the disturbance d(t), the phases of the target and its bounds, and a
``controller`` section that belongs to the ECU side (read by :mod:`controller.params`).

Phases follow each other in time. ``hold`` keeps a constant target, ``sine`` a
sinusoidal one; ``transition`` interpolates target, envelope and bounds linearly from
the end of the phase before to the start of the phase after (the paper's "linear
function near the vertical line" of case 2), so Assumption 1 holds.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from dataclasses import dataclass, field, fields, replace
from functools import cached_property
from pathlib import Path
from typing import Any, Literal

from emulator.expectations import Expectation, check_expectations
from emulator.faults import TIME_EPS_S, FaultSpec, RigControl
from emulator.model.fmu import FmuVariables, Interface
from emulator.model.params import PlantParams, PlantProfile, Realism
from emulator.model.plant import Disturbance, PlantModel
from etcs_common.config import ConfigError, build, check, describe_given, param, read_yaml
from etcs_common.signals import Reference
from etcs_common.text import shorten, shorten_path

PhaseKind = Literal["hold", "sine", "transition"]

#: A scenario name becomes the default output folder out/<name>-<mode>-<law>: a plain file name.
NAME_PATTERN = r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}"
#: The work a scenario may ask for: RK4 sub-steps in the run (ticks x substeps). The paper's
#: cases need 1e4..5e4; 2e8 is a day of a 1 ms, 10-step loop, minutes to hours of CPU time.
MAX_SUBSTEPS_PER_RUN = 200_000_000


@dataclass(frozen=True, kw_only=True)
class Phase:
    """One stretch of the drive cycle, from ``start_s`` to the next phase's start."""

    start_s: float = param(ge=0, le=1e6, unit="s")
    kind: PhaseKind = param("hold")
    target_rad: float = param(math.nan, ge=-1, le=3, doc="hold")
    sine_offset_rad: float = param(math.nan, ge=-1, le=3, doc="sine: offset + amplitude sin(w t + phase)")
    sine_amplitude_rad: float = param(0.0, ge=0, le=2)
    sine_angular_frequency_rad_s: float = param(0.0, ge=0, le=1e4)
    sine_phase_rad: float = param(0.0, ge=-100, le=100)
    envelope_rad: tuple[float, float] | None = param(None, ge=-1, le=3, doc="[Y_l, Y_h]")
    bounds_rad: tuple[float, float] | None = param(None, ge=-1, le=3, doc="[k_c low, k_c high]")

    def validate(self, problems: list[str], source: str, key: str) -> None:
        if self.kind == "transition":
            for name in ("envelope_rad", "bounds_rad"):
                check(
                    problems,
                    getattr(self, name) is None,
                    source,
                    f"{key}.{name}",
                    "a transition interpolates it from its neighbours, so it must not be given",
                )
            return
        needed = "target_rad" if self.kind == "hold" else "sine_offset_rad"
        check(
            problems,
            not math.isnan(getattr(self, needed)),
            source,
            f"{key}.{needed}",
            f"required for a '{self.kind}' phase, but missing",
        )
        for name in ("envelope_rad", "bounds_rad"):
            pair = getattr(self, name)
            if pair is None:
                problems.append(f"{source}: key '{key}.{name}': required for a '{self.kind}' phase, but missing")
            else:
                check(
                    problems,
                    pair[0] < pair[1] or (name == "envelope_rad" and pair[0] == pair[1]),
                    source,
                    f"{key}.{name}",
                    f"expected low {'<=' if name == 'envelope_rad' else '<'} high, but got [{pair[0]:g}, {pair[1]:g}]",
                )
        if self.envelope_rad and self.bounds_rad:
            (y_l, y_h), (k_lo, k_hi) = self.envelope_rad, self.bounds_rad
            check(
                problems,
                k_lo < y_l and y_h < k_hi,
                source,
                f"{key}.envelope_rad",
                f"expected inside the bounds ({k_lo:g}, {k_hi:g}) so that k_a1, k_b1 > 0, but got [{y_l:g}, {y_h:g}]",
            )
            lo, hi = self._target_range()
            check(
                problems,
                y_l - 1e-12 <= lo and hi <= y_h + 1e-12,
                source,
                f"{key}.envelope_rad",
                f"expected to contain the target's range [{lo:g}, {hi:g}] (Assumption 1), but got [{y_l:g}, {y_h:g}]",
            )

    def _target_range(self) -> tuple[float, float]:
        if self.kind == "hold":
            return self.target_rad, self.target_rad
        return self.sine_offset_rad - self.sine_amplitude_rad, self.sine_offset_rad + self.sine_amplitude_rad

    def own_reference(self, t: float) -> Reference:
        """Target and its derivatives at t for a hold or sine phase (not a transition)."""
        assert self.envelope_rad is not None and self.bounds_rad is not None
        if self.kind == "hold":
            angle, rate, accel = self.target_rad, 0.0, 0.0
        else:
            w = self.sine_angular_frequency_rad_s
            arg = w * t + self.sine_phase_rad
            a = self.sine_amplitude_rad
            angle = self.sine_offset_rad + a * math.sin(arg)
            rate = a * w * math.cos(arg)
            accel = -a * w * w * math.sin(arg)
        return Reference(angle, rate, accel, *self.envelope_rad, *self.bounds_rad)


#: An event label: what a tester wrote (the API's mark), kept short and on one line.
MAX_LABEL_CHARS = 200


def starts_by(start_s: float, t: float) -> bool:
    """Whether plant time t has reached ``start_s`` (as a fault's start: within TIME_EPS_S, so a written
    0.3 s is tick 300 at 1 ms although 300 x 0.001 is not 0.3 in floats)."""
    return t >= start_s - TIME_EPS_S


def first_tick_at(start_s: float, period_s: float) -> int:
    """The first tick whose plant time (tick x period) reaches ``start_s`` by :func:`starts_by`."""
    tick = max(math.ceil((start_s - TIME_EPS_S) / period_s) - 1, 0)
    while not starts_by(start_s, tick * period_s):
        tick += 1
    return tick


@dataclass(frozen=True, kw_only=True)
class Stimulus:
    """A manual stimulus: in [start_s, end_s) a constant target replaces the phases' reference (as a hold).

    What the control API's ``PUT /api/stimulus`` sets, written back as a scenario key so that a
    steered run replays (:mod:`emulator.steering`). ``envelope_rad`` omitted: [target, target].
    """

    start_s: float = param(0.0, ge=0, le=1e6, unit="s")
    end_s: float | None = param(None, gt=0, le=1e6, unit="s", doc="omitted: to the end of the run")
    target_rad: float = param(ge=-1, le=3)
    envelope_rad: tuple[float, float] | None = param(None, ge=-1, le=3, doc="[Y_l, Y_h]; omitted: [target, target]")
    bounds_rad: tuple[float, float] = param(ge=-1, le=3, doc="[k_c low, k_c high]")

    def as_phase(self) -> Phase:
        """The hold phase this stimulus is (its validation and its reference are a hold's)."""
        envelope = self.envelope_rad if self.envelope_rad is not None else (self.target_rad, self.target_rad)
        return Phase(start_s=self.start_s, kind="hold", target_rad=self.target_rad, envelope_rad=envelope,
                     bounds_rad=self.bounds_rad)  # fmt: skip

    def validate(self, problems: list[str], source: str, key: str) -> None:
        hold: list[str] = []
        self.as_phase().validate(hold, source, key)
        # A hold phase names its keys below its own ("phases[2].target_rad"); a stimulus at the top names them bare.
        problems.extend(hold if key else [p.replace("key '.", "key '", 1) for p in hold])
        if self.end_s is not None:
            check(problems, self.end_s > self.start_s, source, f"{key}.end_s",
                  f"expected later than start_s ({self.start_s:g}), but got {self.end_s:g}")  # fmt: skip

    def in_force(self, t: float) -> bool:
        return starts_by(self.start_s, t) and (self.end_s is None or not starts_by(self.end_s, t))


@dataclass(frozen=True, kw_only=True)
class Event:
    """An event mark: a label at a time (the trace's ``event`` column, report.json's ``events``, a log comment)."""

    start_s: float = param(0.0, ge=0, le=1e6, unit="s")
    label: str = param()

    def validate(self, problems: list[str], source: str, key: str) -> None:
        problems.extend(f"{source}: key '{key}.label': {p}" for p in label_problems(self.label))


def label_problems(label: str) -> list[str]:
    """Why ``label`` is no event label ([] if it is one): 1..200 printable characters."""
    if not label or len(label) > MAX_LABEL_CHARS or not label.isprintable():
        shown = f"{len(label)} characters" if label.isprintable() else "non-printable characters"
        return [f"expected 1 to {MAX_LABEL_CHARS} printable characters, but got {shown}"]
    return []


@dataclass(frozen=True, kw_only=True)
class InitialState:
    theta_rad: float = param(ge=-1, le=3)
    omega_rad_s: float = param(0.0, ge=-1000, le=1000)


#: The faults that change the native plant's parameters (emulator.faults.faulty_model): an FMU has its own.
PARAMETER_FAULTS = ("motor_open_load", "extra_friction", "disturbance_torque")


@dataclass(frozen=True, kw_only=True)
class PlantConfig:
    """The true plant: the native one (profile, params), or an FMU (``fmu``; docs/fmu.md). ``realism`` is the rig's."""

    profile: PlantProfile = param("paper")
    params: PlantParams = field(default_factory=PlantParams)
    realism: Realism = field(default_factory=Realism)
    fmu: str | None = param(None, doc="an FMI 2.0 or 3.0 FMU as the plant, relative to the scenario file")
    interface: Interface = param("auto", doc="auto: model exchange if the FMU has it, else co-simulation")
    variables: FmuVariables = field(default_factory=FmuVariables)
    #: The FMU's parameters, set before its initialisation: (name, value) pairs (YAML: a mapping of name to number).
    parameters: tuple[tuple[str, float], ...] = ()

    def resolved_interface(self) -> str:
        """The FMU's interface the rig runs ("auto" resolved); "" for the native plant or an FMU that does not load."""
        if self.fmu is None:
            return ""
        from emulator.model.fmu import describe_fmu

        try:
            return describe_fmu(Path(self.fmu), self.interface, self.variables, self.parameters).interface
        except ConfigError:  # its problems are validate's to report
            return ""

    def validate(self, problems: list[str], source: str, key: str) -> None:
        prefix = f"{key}." if key else ""
        if self.fmu is None:
            for name in ("interface", "variables", "parameters"):
                check(problems, getattr(self, name) == getattr(PlantConfig(), name), source, f"{prefix}{name}",
                      "applies to an FMU plant only, but plant.fmu is not given")  # fmt: skip
            return
        from emulator.model.fmu import describe_fmu

        try:
            describe_fmu(Path(self.fmu), self.interface, self.variables, self.parameters)
        except ConfigError as error:
            problems.extend(f"{source}: key '{prefix}fmu': {p}" for p in error.problems)


@dataclass(frozen=True, kw_only=True)
class MetricsConfig:
    settling_band_fraction: float = param(
        0.02, gt=0, lt=1, doc="settled = |z1| within this fraction of the phase's target level"
    )


@dataclass(frozen=True, kw_only=True)
class Scenario:
    name: str = param(pattern=NAME_PATTERN, pattern_doc="it names the output folder")
    description: str = param("")
    duration_s: float = param(gt=0, le=1e5, unit="s")
    control_period_s: float = param(0.001, gt=0, le=1, unit="s")
    substeps: int = param(10, ge=1, le=10000, doc="RK4 steps per control period")
    seed: int = param(0, ge=0, le=2**32 - 1)
    command_timeout_s: float = param(0.02, gt=0, le=60, unit="s", doc="plant time without a valid command")
    initial_state: InitialState = field(default_factory=lambda: InitialState(theta_rad=0.0349))
    plant: PlantConfig = field(default_factory=PlantConfig)
    disturbance: Disturbance = field(default_factory=Disturbance)
    phases: tuple[Phase, ...] = param(())
    metrics: MetricsConfig = field(default_factory=MetricsConfig)
    faults: tuple[FaultSpec, ...] = param((), doc="injected faults, see emulator.faults")
    rig_control: RigControl = field(default_factory=RigControl)
    expect: tuple[Expectation, ...] = param((), doc="checks on the firmware's behaviour, see emulator.expectations")
    stimulus: tuple[Stimulus, ...] = param((), doc="manual stimuli overriding the phases' reference")
    events: tuple[Event, ...] = param((), doc="event marks (a steered run's, replayed)")

    def __post_init__(self) -> None:
        object.__setattr__(self, "_starts", tuple(p.start_s for p in self.phases))
        object.__setattr__(self, "_stimuli", tuple((s, s.as_phase()) for s in self.stimulus))

    @property
    def step_s(self) -> float:
        return self.control_period_s / self.substeps

    @cached_property  # asked twice a period in a run: the fields it comes from are frozen
    def ticks(self) -> int:
        """Control periods in the run (plant time is always tick * period, never a running sum)."""
        return round(self.duration_s / self.control_period_s)

    def plant_model(self) -> PlantModel:
        """The plant's model; an FMU plant is instantiated here, a new instance per call (it keeps a state)."""
        plant = self.plant
        if plant.fmu is None:
            return PlantModel(plant.params, plant.profile, plant.realism, self.disturbance)
        from emulator.model.fmu import FmuPlant, FmuPlantModel, describe_fmu

        description = describe_fmu(Path(plant.fmu), plant.interface, plant.variables, plant.parameters)
        fmu = FmuPlant(description, plant.parameters, self.initial_state.theta_rad, self.initial_state.omega_rad_s)
        return FmuPlantModel(plant.params, plant.profile, plant.realism, self.disturbance, fmu=fmu)

    def phase_index(self, t: float) -> int:
        return max(bisect_right(self._starts, t) - 1, 0)  # type: ignore[attr-defined]

    def reference(self, t: float) -> Reference:
        """The target, its derivatives, envelope and bounds at plant time t (a stimulus in force overrides phases)."""
        if self.stimulus:
            for stimulus, phase in self._stimuli:  # type: ignore[attr-defined]
                if stimulus.in_force(t):
                    return phase.own_reference(t)
        i = self.phase_index(t)
        phase = self.phases[i]
        if phase.kind != "transition":
            return phase.own_reference(t)
        before, after = self.phases[i - 1], self.phases[i + 1]
        t0, t1 = phase.start_s, after.start_s
        start, end = before.own_reference(t0), after.own_reference(t1)
        frac = (t - t0) / (t1 - t0)
        slope = (end.angle_rad - start.angle_rad) / (t1 - t0)
        mix = [a + frac * (b - a) for a, b in zip(start, end, strict=True)]
        return Reference(mix[0], slope, 0.0, *mix[3:])

    def _validate_faults(self, problems: list[str], source: str) -> None:
        """The faults' rules that need the rest of the scenario (each fault checks its own)."""
        for i, fault in enumerate(self.faults):
            key = f"faults[{i}]"
            check(problems, fault.start_s < self.duration_s, source, f"{key}.start_s",
                  f"expected before the end of the run ({self.duration_s:g} s), but got {fault.start_s:g}")  # fmt: skip
            self.check_fault_fits(fault, problems, source, key)

    def refused_fault_kinds(self) -> dict[str, str]:
        """The fault kinds this scenario's plant cannot take, and why: an FMU's (docs/fmu.md); none for the native."""
        plant = self.plant
        if plant.fmu is None:
            return {}
        why = {kind: f"a '{kind}' fault changes the native plant's parameters, which an FMU plant does not take"
               for kind in PARAMETER_FAULTS}  # fmt: skip
        if plant.resolved_interface() == "co_simulation":
            why["plate_stuck"] = ("a 'plate_stuck' fault sets the plate's state, which a co-simulation FMU does not "
                                  "let the rig set")  # fmt: skip
        return why

    def check_fault_fits(self, fault: FaultSpec, problems: list[str], source: str, key: str) -> None:
        """The rules of a fault that need this scenario's plant (a scenario fault's, and one the API injects)."""
        realism = self.plant.realism
        prefix = f"{key}." if key else ""
        why = self.refused_fault_kinds().get(fault.kind)
        if why is not None:
            problems.append(f"{source}: key '{prefix}kind': {why}")
        if fault.voltage_v is not None:
            check(problems, fault.voltage_v <= realism.sensors.reference_v, source, f"{prefix}voltage_v",
                  f"expected at most the sensor reference ({realism.sensors.reference_v:g} V), "
                  f"but got {fault.voltage_v:g}")  # fmt: skip
        if fault.angle_rad is not None and realism.end_stops:
            low, high = realism.end_stop_low_rad, realism.end_stop_high_rad
            check(problems, low <= fault.angle_rad <= high, source, f"{prefix}angle_rad",
                  f"expected between the end stops [{low:g}, {high:g}], but got {fault.angle_rad:g}")  # fmt: skip

    def work_problem(self, duration_name: str = "duration_s") -> str:
        """Why the run exceeds MAX_SUBSTEPS_PER_RUN, or "" (in floats: a 1e-320 s period must not overflow)."""
        substeps = self.duration_s / self.control_period_s * self.substeps
        if substeps <= MAX_SUBSTEPS_PER_RUN:
            return ""
        return (
            f"expected at most {MAX_SUBSTEPS_PER_RUN:.0e} RK4 sub-steps per run ({duration_name} / control_period_s"
            f" x substeps), but got {self.duration_s:g} s / {self.control_period_s:g} s x {self.substeps}"
            f" = {substeps:.3g}"
        )

    def _validate_steering(self, problems: list[str], source: str) -> None:
        """The stimuli and events in the run, in order; stimuli one at a time (each checks itself as a hold)."""
        starts = [("stimulus", i, s.start_s) for i, s in enumerate(self.stimulus)]
        starts += [("events", i, e.start_s) for i, e in enumerate(self.events)]
        for name, i, start_s in starts:
            check(problems, start_s < self.duration_s, source, f"{name}[{i}].start_s",
                  f"expected before the end of the run ({self.duration_s:g} s), but got {start_s:g}")  # fmt: skip
        for i, (a, b) in enumerate(zip(self.stimulus, self.stimulus[1:], strict=False)):
            end = a.end_s if a.end_s is not None else math.inf
            check(problems, b.start_s >= end, source, f"stimulus[{i + 1}].start_s",
                  f"expected at or after stimulus[{i}]'s end ({end:g}; stimuli follow each other without "
                  f"overlapping), but got {b.start_s:g}")  # fmt: skip
        for i, (e, f) in enumerate(zip(self.events, self.events[1:], strict=False)):
            check(problems, f.start_s >= e.start_s, source, f"events[{i + 1}].start_s",
                  f"expected at or after events[{i}].start_s ({e.start_s:g}), but got {f.start_s:g}")  # fmt: skip

    def _validate_fmu(self, problems: list[str], source: str) -> None:
        """What an FMU plant cannot take: the native disturbance, faults that change native parameters."""
        if self.plant.fmu is None:
            return
        check(problems, self.disturbance == Disturbance(), source, "disturbance",
              "the plant is an FMU, which has its own: set its disturbance through plant.parameters")  # fmt: skip

    def validate(self, problems: list[str], source: str, key: str) -> None:
        self._validate_faults(problems, source)
        self._validate_steering(problems, source)
        self._validate_fmu(problems, source)
        check_expectations(self.expect, {f.kind for f in self.faults}, self.rig_control.accept_fault_commands,
                           len(self.phases), problems, source)  # fmt: skip
        if not self.phases:
            problems.append(f"{source}: key 'phases': expected at least one phase, but got none")
            return
        check(
            problems,
            self.phases[0].start_s == 0,
            source,
            "phases[0].start_s",
            f"expected 0 (the first phase starts the run), but got {self.phases[0].start_s:g}",
        )
        for i, (a, b) in enumerate(zip(self.phases, self.phases[1:], strict=False)):
            check(
                problems,
                b.start_s > a.start_s,
                source,
                f"phases[{i + 1}].start_s",
                f"expected later than phases[{i}].start_s ({a.start_s:g}), but got {b.start_s:g}",
            )
        for i, p in enumerate(self.phases):
            if p.kind == "transition":
                check(
                    problems,
                    0 < i < len(self.phases) - 1
                    and self.phases[i - 1].kind != "transition"
                    and self.phases[i + 1].kind != "transition",
                    source,
                    f"phases[{i}].kind",
                    "expected a transition to sit between two non-transition phases",
                )
        check(problems, self.step_s <= self.control_period_s, source, "substeps", "expected at least 1")
        work_problem = self.work_problem()
        if work_problem:
            problems.append(f"{source}: key 'control_period_s': {work_problem}")
        check(problems, self.command_timeout_s >= 2 * self.control_period_s, source, "command_timeout_s",
              f"expected at least two control periods ({2 * self.control_period_s:g} s), "
              f"but got {self.command_timeout_s:g}")  # fmt: skip
        if problems:
            return
        ref = self.reference(0.0)
        theta0 = self.initial_state.theta_rad
        check(
            problems,
            ref.bound_low_rad < theta0 < ref.bound_high_rad,
            source,
            "initial_state.theta_rad",
            f"expected inside the bounds ({ref.bound_low_rad:g}, {ref.bound_high_rad:g}) at t = 0, but got {theta0:g}",
        )
        z1 = theta0 - ref.angle_rad
        k_a1, k_b1 = ref.error_limits()
        check(
            problems,
            -k_a1 < z1 < k_b1,
            source,
            "initial_state.theta_rad",
            f"expected a tracking error z1(0) inside (-k_a1, k_b1) = ({-k_a1:g}, {k_b1:g}), but got {z1:g}",
        )


CONTROLLER_SECTION = "controller"


def scenario_keys() -> tuple[str, ...]:
    """The top-level keys a scenario file may have: a file (or a ``base:``) with none of them is not one."""
    return (*(f.name for f in fields(Scenario) if f.init), CONTROLLER_SECTION)


def scenario_from_mapping(data: dict[str, Any], *, source: str) -> Scenario:
    """Build the rig side of a scenario; the ``controller`` section is left to the ECU side."""
    rig_part = {k: v for k, v in data.items() if k != CONTROLLER_SECTION}
    plant = rig_part.get("plant")
    if isinstance(plant, dict) and ("fmu" in plant or "parameters" in plant):
        rig_part["plant"] = _fmu_plant_part(plant, source)
    return build(Scenario, rig_part, source=source)


def _fmu_plant_part(plant: dict[str, Any], source: str) -> dict[str, Any]:
    """``plant.fmu`` made relative to the scenario's folder, ``plant.parameters`` (a mapping) as checked pairs."""
    plant = dict(plant)
    fmu = plant.get("fmu")
    if isinstance(fmu, str) and fmu and "\0" not in fmu:
        path = Path(fmu).expanduser()
        plant["fmu"] = str(path if path.is_absolute() else Path(source).parent / path)
    parameters = plant.get("parameters")
    if parameters is None:
        return plant
    shown = shorten_path(source)
    if not isinstance(parameters, dict):
        raise ConfigError([f"{shown}: key 'plant.parameters': expected a mapping of FMU parameter to value, "
                           f"but got {describe_given(parameters)}"])  # fmt: skip
    problems, pairs = [], []
    for name, value in parameters.items():
        number = float(value) if isinstance(value, (bool, int, float)) else math.nan
        if not isinstance(name, str) or not name or not math.isfinite(number):
            problems.append(f"{shown}: key 'plant.parameters.{shorten(str(name), 60)}': expected a finite number "
                            f"or true/false, but got {describe_given(value)}")  # fmt: skip
        else:
            pairs.append([name, number])
    if problems:
        raise ConfigError(problems)
    plant["parameters"] = pairs
    return plant


def load_scenario(path: str | Path, *, duration_s: float | None = None) -> Scenario:
    """Load and check a scenario; ``duration_s`` overrides its length (the CLIs' --duration)."""
    scenario = scenario_from_mapping(read_yaml(path, kind="scenario", known=scenario_keys()), source=str(path))
    if duration_s is None:
        return scenario
    if not 0 < duration_s <= 1e5:
        raise ConfigError([f"--duration: expected a number in (0, 100000] s, but got {duration_s:g}"])
    scenario = replace(scenario, duration_s=duration_s)
    work_problem = scenario.work_problem("--duration")
    if work_problem:
        raise ConfigError([f"--duration: {work_problem}"])
    return scenario


__all__ = [
    "ConfigError", "Event", "Phase", "Scenario", "Stimulus", "first_tick_at", "label_problems", "load_scenario",
    "scenario_from_mapping", "starts_by",
]  # fmt: skip
