"""One control period of the rig: the command rule and the integrator, shared by every path.

The emulator node (:meth:`emulator.node.EmulatorNode.advance`), the offline simulator
(:mod:`hil.offline.simulate`, one sub-step at a time since its controller runs at every sub-step)
and the re-simulation of a log (:mod:`hil.logs.resim`) all advance the plant through
:func:`integrate_period`, and the node and ``resim`` turn received commands into sub-step
requests through :func:`period_switches` and :func:`period_requests`. All are pure functions.

What a trace row carries (a decision, see docs/model-decisions.md): row k is the state at
t_k and the voltages in force at the *end* of period k, at its last sub-step. That is
the command answering status k whenever it came within the period (lock-step: at once;
real time: part-way through), the CommandTimeout flag of the same sub-step, and the
voltage the next status (k + 1) reports as AppliedVoltage, and from which ETC_Sensors
computes the motor current: the status, the sensors and the trace agree.

:class:`PeriodIntegrator` runs the numba kernel (:func:`emulator.model.compiled.integrate_packed_period`,
equal bit for bit) or this module's pure-Python definition; :func:`integrator_for` says
which a run should take.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from operator import itemgetter
from typing import Any, NamedTuple

from emulator.model.plant import PlantModel, applied_voltage, substep

#: A fraction of a sub-step: an arrival computed as k h, give or take the rounding of offset / h,
#: takes over at sub-step k, not k + 1 (lock-step's arrival at 0 is sub-step 0).
_ARRIVAL_TOLERANCE = 1e-9


def arrival_substep(offset_s: float, step_s: float) -> int:
    """The sub-step a command arriving ``offset_s`` into its period takes over at: the first that starts at or after it.

    ``substeps`` or more: it came after the period's last sub-step began (:func:`period_requests`
    puts it in force from the next period).
    """
    return math.ceil(offset_s / step_s - _ARRIVAL_TOLERANCE)


_SUBSTEP = itemgetter(0)


def period_switches(arrivals: Iterable[tuple[float, float]], step_s: float) -> list[tuple[int, float]]:
    """:func:`period_requests`' ``switches`` from one period's commands, (offset_s, volts) in arrival order.

    Sorted by sub-step, stably: of two in one sub-step the later arrival stays after, and wins.
    """
    switches = [(arrival_substep(offset, step_s), volts) for offset, volts in arrivals]
    switches.sort(key=_SUBSTEP)  # list.sort is stable
    return switches


class PeriodRequests(NamedTuple):
    """What the ECU asked for at each sub-step of one period, and the command state after it."""

    request_v: list[float]  # per sub-step: the command in force, 0 V while the timeout holds
    timed_out: list[bool]  # per sub-step: more than the command timeout since the last valid command
    voltage_v: float  # the command in force after the period (a late arrival included)
    last_valid_substep: int | None  # absolute sub-step index of the last valid command


def period_requests(
    switches: Sequence[tuple[int, float]],
    voltage_v: float,
    last_valid_substep: int | None,
    *,
    first_substep: int,
    substeps: int,
    timeout_substeps: int,
) -> PeriodRequests:
    """The zero-order hold of the commands of one period.

    ``switches`` are (sub-step, volts), sorted by sub-step with arrival order kept (as
    :func:`period_switches` makes them from arrival offsets): each
    command takes over at its sub-step, of two in one sub-step the later wins, and one
    at or beyond ``substeps`` (it arrived after the last sub-step began) is in force from
    the next period. More than ``timeout_substeps`` since the last valid command (none
    yet counts from sub-step 0) means 0 V.
    """
    since = first_substep - (last_valid_substep if last_valid_substep is not None else 0)
    if not switches and since + substeps - 1 <= timeout_substeps:  # the common case: nothing changes
        return PeriodRequests([voltage_v] * substeps, [False] * substeps, voltage_v, last_valid_substep)
    if len(switches) == 1 and switches[0][0] == 0 and substeps - 1 <= timeout_substeps:  # one, at once (lock-step)
        volts = switches[0][1]
        return PeriodRequests([volts] * substeps, [False] * substeps, volts, first_substep)
    requests: list[float] = []
    timed_out: list[bool] = []
    pending = list(switches)
    for sub in range(substeps):
        while pending and pending[0][0] <= sub:
            voltage_v = pending.pop(0)[1]
            last_valid_substep = first_substep + sub
        held = first_substep + sub - (last_valid_substep if last_valid_substep is not None else 0) > timeout_substeps
        timed_out.append(held)
        requests.append(0.0 if held else voltage_v)
    if pending:
        voltage_v = pending[-1][1]
        last_valid_substep = first_substep + substeps
    return PeriodRequests(requests, timed_out, voltage_v, last_valid_substep)


class PeriodResult(NamedTuple):
    theta_rad: float
    omega_rad_s: float
    applied_first_v: float  # what the bridge applied at the first sub-step
    applied_last_v: float  # ... and at the last one (the next status's AppliedVoltage)
    saturated: bool  # the supply clipped a request in the period
    impact_speeds: tuple[float, ...]  # each end-stop impact in the period, in order


def integrate_period(
    t0: float,
    step_s: float,
    theta_rad: float,
    omega_rad_s: float,
    bridge_v: Sequence[float],
    model: PlantModel,
    stuck_angle_rad: float | None = None,
) -> PeriodResult:
    """``len(bridge_v)`` sub-steps from t0, sub-step i at t0 + i h with ``bridge_v[i]`` asked of the bridge.

    A stuck plate (``stuck_angle_rad``) is held still at that angle; the bridge still
    applies its voltage. The caller checks the result for a non-finite state.
    """
    theta, omega = theta_rad, omega_rad_s
    first = applied = math.nan
    saturated = False
    impacts: list[float] = []
    # An FMU plant (emulator.model.fmu.FmuPlantModel) steps itself: RK4 over its derivatives, or its doStep.
    external = getattr(model, "external_substep", None)
    for sub, request in enumerate(bridge_v):
        if stuck_angle_rad is None:
            if external is not None:
                theta, omega, applied, impact = external(t0 + sub * step_s, theta, omega, request, step_s)
            else:
                theta, omega, applied, impact = substep(t0 + sub * step_s, theta, omega, request, step_s, model)
            if impact.speed_rad_s > 0:
                impacts.append(impact.speed_rad_s)
        else:
            theta, omega, applied = stuck_angle_rad, 0.0, applied_voltage(request, model.realism)
        if applied != request:  # the supply clipped it
            saturated = True
        if sub == 0:
            first = applied
    return PeriodResult(theta, omega, first, applied, saturated, tuple(impacts))


#: What numba costs a process before its first compiled period: about 0.3 s to import and
#: 0.4 s for its first kernel call (its compiler's start-up, even from the on-disk cache),
#: against about 25 us saved per period. Lock-step runs shorter than this take the
#: pure-Python integrator (the same numbers bit for bit), so a short run starts fast.
COMPILED_PAYS_AFTER_PERIODS = 30_000


#: Why an FMU plant runs the pure-Python integrator (its ``engine_note``).
FMU_NOTE = "an FMU plant: the pure-Python integrator calls the FMU (the compiled kernel knows the native plant only)"


def integrator_for(clock_kind: str, periods: int, *, fmu: bool = False) -> PeriodIntegrator:
    """The integrator a run should use, warmed up before its clock starts.

    Real time always takes the compiled one: what counts there is each period's margin,
    and the first call's start-up happens here, not inside the first period. An FMU plant
    (``fmu``) always takes the pure-Python one, which calls the FMU.
    """
    if fmu:
        integrator = PeriodIntegrator(reference=True)
        integrator.engine_note = FMU_NOTE
        return integrator
    compiled = clock_kind != "lockstep" or periods >= COMPILED_PAYS_AFTER_PERIODS
    return PeriodIntegrator(reference=not compiled)


class PeriodIntegrator:
    """:func:`integrate_period`, through the compiled kernel when numba can run it.

    ``engine`` says which ("compiled" or "reference"), ``engine_note`` why the reference
    runs when the compiled one was asked for. The plant's constants are derived once per
    model object (a fault switches models; each is kept while the integrator lives).
    """

    def __init__(self, *, reference: bool = False) -> None:
        self.engine, self.engine_note = "reference", ""
        self._kernel: Any = None
        self._constants: dict[int, tuple[PlantModel, Any]] = {}
        if reference:
            return
        try:
            import numpy as np

            from emulator.model import compiled
        except ImportError as error:  # no numba: the reference runs, and says why
            self.engine_note = f"numba is not available ({error})"
            return
        self.engine, self._kernel, self._np = "compiled", compiled.integrate_packed_period, np
        self._impacts = np.empty(16)

    def warm_up(self, model: PlantModel) -> None:
        """Make the first call now (numba's start-up, about 0.4 s), not in a period of the run.

        Only the compiled kernel needs it, and an FMU plant must not be stepped outside the run.
        """
        if self._kernel is not None and getattr(model, "external_substep", None) is None:
            self(0.0, 1e-4, 0.0, 0.0, [0.0], model)

    def __call__(
        self,
        t0: float,
        step_s: float,
        theta_rad: float,
        omega_rad_s: float,
        bridge_v: Sequence[float],
        model: PlantModel,
        stuck_angle_rad: float | None = None,
    ) -> PeriodResult:
        if self._kernel is None or getattr(model, "external_substep", None) is not None:
            return integrate_period(t0, step_s, theta_rad, omega_rad_s, bridge_v, model, stuck_angle_rad)
        cached = self._constants.get(id(model))
        if cached is None:
            from emulator.model.compiled import packed_constants

            cached = self._constants[id(model)] = (model, packed_constants(model))
        if len(bridge_v) > len(self._impacts):
            self._impacts = self._np.empty(len(bridge_v))
        stuck = stuck_angle_rad is not None
        try:
            theta, omega, first, last, saturated, count = self._kernel(
                cached[1], float(t0), float(step_s), float(theta_rad), float(omega_rad_s),
                self._np.asarray(bridge_v, dtype=float), stuck, 0.0 if stuck_angle_rad is None else stuck_angle_rad,
                self._impacts,
            )  # fmt: skip
        except Exception as error:  # numba's own errors (it cannot build the kernel here): the reference runs
            from numba.core.errors import NumbaError

            if not isinstance(error, NumbaError):
                raise
            self._kernel, self.engine = None, "reference"
            self.engine_note = f"the compiled kernel could not be built: {type(error).__name__}: {str(error)[:200]}"
            return integrate_period(t0, step_s, theta_rad, omega_rad_s, bridge_v, model, stuck_angle_rad)
        impacts = tuple(self._impacts[:count].tolist()) if count else ()
        return PeriodResult(theta, omega, first, last, saturated, impacts)
