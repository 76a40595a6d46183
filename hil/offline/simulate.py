"""Offline simulation: plant and law called directly, no bus, law at every RK4 step.

This is how the paper's own figures were made (a continuous-time controller), and what
reproduces them; ``etcs-hil run`` shows what changes when the loop closes over CAN at
the control rate.

Two engines give the same trace bit for bit (``tests/test_compiled.py``): the compiled
one (numba kernels in :mod:`emulator.model.compiled` and :mod:`controller.compiled`, the
default) and the reference one, the pure-Python functions of :mod:`emulator.model.plant` and
:mod:`controller.laws` (``reference=True``, and whenever the compiled one cannot run:
:attr:`SimulationResult.engine_note` says why).
"""

from __future__ import annotations

import functools
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from controller import laws
from controller.params import ControllerParams
from emulator.model.fmu import FmuError
from emulator.model.period import integrate_period
from emulator.model.plant import applied_voltage, on_end_stop
from emulator.scenario import Scenario
from emulator.trace import COLUMNS, Trace, TraceRecorder, TraceRow
from etcs_common.errors import EXIT_BAD_INPUT, Abort
from etcs_common.signals import Measurement

try:
    from controller import compiled as law_kernels
    from emulator.model import compiled as plant_kernels
    from hil.offline import kernel_row

    NUMBA_MISSING = ""
except ImportError as error:  # no numba: the reference path runs, and the result says so
    NUMBA_MISSING = f"numba is not available ({error})"

Engine = Literal["compiled", "reference"]
#: Why an FMU plant runs the reference path: the compiled kernels hold the native plant's formula.
FMU_NOTE = "an FMU plant: the reference path runs, calling the FMU (docs/fmu.md)"
#: Why a scenario with ``stimulus:`` runs the reference path: the compiled kernels evaluate the phase table only.
STIMULUS_NOTE = "the compiled kernel knows the phases only: a scenario with stimulus: runs the reference path"

#: Control periods per kernel call: between calls ``stop`` is looked at (1 000 periods take about 1 ms).
CHUNK_TICKS = 1000


@dataclass(frozen=True)
class SimulationResult:
    trace: Trace
    barrier_exits: int
    completed: bool = True  # False if stopped (a signal, or an abort) before the scenario ended
    abort: Abort | None = None  # the plant state became non-finite (the trace ends at the last finite row)
    engine: Engine = "reference"  # which path computed the trace
    engine_note: str = ""  # why the reference path ran although the compiled one was asked for ("" = it was not)


def simulate(
    scenario: Scenario, controller: ControllerParams, stop: threading.Event | None = None, *, reference: bool = False,
    progress: Callable[[int], None] | None = None, rows: Callable[[np.ndarray], None] | None = None,
) -> SimulationResult:  # fmt: skip
    """Simulate the scenario to its end, or until ``stop`` is set or the plant state stops being finite.

    ``reference=True`` runs the pure-Python functions instead of their compiled kernels (same result, slower).
    ``progress`` is told the periods done, every CHUNK_TICKS of them. ``rows`` (the compiled path) is given
    the trace's rows computed so far after each kernel call: the first rows of one array, which do not
    change after (:class:`emulator.trace.TraceStream` writes them while the kernel goes on).
    """
    if reference:
        return simulate_reference(scenario, controller, stop, progress=progress)
    kernel, note = _compiled_kernel()
    if scenario.stimulus:
        kernel, note = None, STIMULUS_NOTE
    if scenario.plant.fmu is not None:
        kernel, note = None, FMU_NOTE
    if kernel is not None:
        try:
            return _simulate_compiled(kernel, scenario, controller, stop, progress, rows)
        except Exception as error:  # numba's own errors (a compiler that cannot build the kernel here)
            if not _is_numba_error(error):
                raise
            note = f"the compiled kernel could not be built: {type(error).__name__}: {str(error)[:200]}"
    result = simulate_reference(scenario, controller, stop, progress=progress)
    return SimulationResult(
        result.trace, result.barrier_exits, result.completed, result.abort, engine="reference", engine_note=note
    )


def simulate_reference(
    scenario: Scenario, controller: ControllerParams, stop: threading.Event | None = None, *,
    progress: Callable[[int], None] | None = None,
) -> SimulationResult:  # fmt: skip
    """The pure-Python path: :mod:`emulator.model.plant` and :mod:`controller.laws`, the readable definition."""
    model = scenario.plant_model()
    realism = model.realism
    h = scenario.step_s
    theta, omega = scenario.initial_state.theta_rad, scenario.initial_state.omega_rad_s
    state = laws.initial_state(controller)
    recorder = TraceRecorder()
    n = scenario.substeps
    abort: Abort | None = None
    for tick in range(scenario.ticks + 1):
        if progress is not None and tick % CHUNK_TICKS == 0:
            progress(tick)
        # The last row is the state at the end, with no integration after it (also when stopped early).
        final = tick == scenario.ticks or (stop is not None and stop.is_set())
        t_tick = tick * scenario.control_period_s
        theta0, omega0 = theta, omega
        first = None
        period_impact = 0.0
        for sub in range(1 if final else n):
            t = t_tick + sub * h
            ref = scenario.reference(t)
            out, state = laws.step(Measurement(theta, omega), ref, controller, state, h)
            if first is None:
                first = (ref, out)
            if final:
                break
            # The rig's period integrator, one sub-step long: the law runs at every sub-step here.
            try:
                step = integrate_period(t, h, theta, omega, (out.voltage_v,), model)
            except FmuError as error:  # the FMU plant failed: the run ends with this period's row (docs/fmu.md)
                abort = Abort(str(error), EXIT_BAD_INPUT)
                break
            theta, omega = step.theta_rad, step.omega_rad_s
            period_impact = max(period_impact, *step.impact_speeds) if step.impact_speeds else period_impact
        assert first is not None
        ref, out = first
        recorder.append(TraceRow.at(
            t_tick, theta0, omega0, ref, u_request=out.voltage_v, u_applied=applied_voltage(out.voltage_v, realism),
            z1=out.z1_rad, z2=out.z2_rad_s, eta_hat=out.eta_hat, command_timeout=False,
            end_stop_contact=on_end_stop(theta0, realism), impact_speed=period_impact,
        ))  # fmt: skip
        if final or abort is not None:
            break
        if not (math.isfinite(theta) and math.isfinite(omega)):  # the row above is the last finite one
            abort = Abort.plant_diverged(t_tick, scenario.control_period_s, theta, omega)
            break
    completed = abort is None and tick == scenario.ticks
    return SimulationResult(recorder.trace(), state.barrier_exits, completed, abort)


def _simulate_compiled(
    kernel: Any, scenario: Scenario, controller: ControllerParams, stop: threading.Event | None,
    progress: Callable[[int], None] | None = None, on_rows: Callable[[np.ndarray], None] | None = None,
) -> SimulationResult:  # fmt: skip
    """The same loop as :func:`simulate_reference`, CHUNK_TICKS periods per kernel call.

    The kernel lets go of the interpreter lock: ``on_rows``'s thread formats rows meanwhile.
    """
    plant = plant_kernels.plant_constants(scenario.plant_model())
    law, phases = law_kernels.law_constants(controller), plant_kernels.phase_table(scenario)
    law_state = law_kernels.state_tuple(laws.initial_state(controller))
    period, substeps, h = float(scenario.control_period_s), int(scenario.substeps), float(scenario.step_s)
    theta, omega = float(scenario.initial_state.theta_rad), float(scenario.initial_state.omega_rad_s)
    # Column-major: the report, the figure and the trace writers read the trace column by column (a column
    # is then contiguous: the report takes half the time); pages are touched only as rows are written.
    rows = np.empty((scenario.ticks + 1, len(COLUMNS)), order="F")
    tick = 0
    while True:
        stopping = stop is not None and stop.is_set()
        end = tick if stopping else min(tick + CHUNK_TICKS, scenario.ticks)
        final = stopping or end == scenario.ticks  # the kernel then writes the row of `end` with no integration
        theta, omega, law_state, written, diverged = kernel(
            plant, law, phases, period, substeps, h, tick, end, final, theta, omega, law_state, rows
        )
        if diverged or final:
            break
        tick = end
        if on_rows is not None:
            on_rows(rows[:written])
        if progress is not None:
            progress(tick)
    abort = Abort.plant_diverged((written - 1) * period, period, theta, omega) if diverged else None
    completed = not diverged and written == scenario.ticks + 1
    return SimulationResult(Trace(rows[:written]), law_state[2], completed, abort, engine="compiled")


def _is_numba_error(error: Exception) -> bool:
    from numba.core.errors import NumbaError

    return isinstance(error, NumbaError)


@functools.cache
def _compiled_kernel() -> tuple[Any, str]:
    """(the kernel, "") or (None, why the compiled path cannot run here)."""
    if NUMBA_MISSING:
        return None, NUMBA_MISSING
    unwritten = kernel_row.unwritten_columns()
    if unwritten:
        return None, f"the compiled kernel writes no value for the trace's column(s) {', '.join(unwritten)}"
    # "nogil" in the closure: numba's cache keys on the closure, not on njit's flags.
    return _build_kernel(kernel_row.callees_digest((plant_kernels, law_kernels)) + ";nogil"), ""


def _build_kernel(sources_digest: str) -> Any:
    """The whole-period loop as a numba kernel; its callees are this module's globals, its closure only the digest."""

    def run_periods(
        plant: Any, law: Any, phases: Any, period: float, substeps: int, h: float, tick: int, end: int, final: bool,
        theta: float, omega: float, law_state: Any, rows: np.ndarray,
    ) -> tuple[float, float, Any, int, bool]:  # fmt: skip
        """Periods tick..end-1, and the row of ``end`` if ``final``: (theta, omega, law state, rows, diverged)."""
        _ = sources_digest  # in the closure, hence in numba's cache key
        one_request, impact_speeds = np.empty(1), np.empty(1)  # the period integrator's, one sub-step long
        while tick <= end:
            last = tick == end
            if last and not final:
                break
            t_tick = tick * period
            theta0, omega0 = theta, omega
            # sub-step 0 (at t_tick + 0 h, which is t_tick): its reference and law output go in the row
            ref = plant_kernels.reference(phases, t_tick)
            out, law_state = law_kernels.law_step(law, theta, omega, ref, law_state, h)
            period_impact = 0.0
            if not last:
                voltage = out[0]
                for sub in range(substeps):
                    t = t_tick + sub * h
                    if sub > 0:
                        sub_ref = plant_kernels.reference(phases, t)
                        sub_out, law_state = law_kernels.law_step(law, theta, omega, sub_ref, law_state, h)
                        voltage = sub_out[0]
                    one_request[0] = voltage
                    theta, omega, _, _, _, hits = plant_kernels.integrate_period(
                        plant, t, h, theta, omega, one_request, False, 0.0, impact_speeds
                    )
                    if hits:
                        hit = impact_speeds[0]
                        period_impact = hit if hit > period_impact else period_impact  # max(period_impact, hit)
            kernel_row.write_row(
                rows[tick], t_tick, theta0, omega0, ref, out, plant_kernels.applied_voltage(plant, out[0]),
                plant_kernels.on_end_stop(plant, theta0), period_impact,
            )  # fmt: skip
            tick += 1
            if last or not (math.isfinite(theta) and math.isfinite(omega)):  # a non-finite row ends the run
                return theta, omega, law_state, tick, not last
        return theta, omega, law_state, tick, False

    from etcs_common.jit import compiled

    return compiled(run_periods, nogil=True)
