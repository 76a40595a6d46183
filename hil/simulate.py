"""Offline simulation: plant and law called directly, no bus, law at every RK4 step.

This is how the paper's own figures were made (a continuous-time controller), and what
reproduces them; ``etcs-hil run`` shows what changes when the loop closes over CAN at
the control rate.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

from controller import laws
from controller.params import ControllerParams
from emulator.node import Abort
from emulator.plant import applied_voltage, on_end_stop, substep
from emulator.scenario import Scenario
from emulator.trace import Trace, TraceRecorder
from etcs_common.signals import Measurement


@dataclass(frozen=True)
class SimulationResult:
    trace: Trace
    barrier_exits: int
    completed: bool = True  # False if stopped (a signal, or an abort) before the scenario ended
    abort: Abort | None = None  # the plant state became non-finite (the trace ends at the last finite row)


def simulate(scenario: Scenario, controller: ControllerParams, stop: threading.Event | None = None) -> SimulationResult:
    """Simulate the scenario to its end, or until ``stop`` is set or the plant state stops being finite."""
    model = scenario.plant_model()
    realism = model.realism
    h = scenario.step_s
    theta, omega = scenario.initial_state.theta_rad, scenario.initial_state.omega_rad_s
    state = laws.initial_state(controller)
    recorder = TraceRecorder()
    n = scenario.substeps
    abort: Abort | None = None
    for tick in range(scenario.ticks + 1):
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
            theta, omega, _, hit = substep(t, theta, omega, out.voltage_v, h, model)
            period_impact = max(period_impact, hit.speed_rad_s)
        assert first is not None
        ref, out = first
        recorder.record(
            t=t_tick, theta=theta0, omega=omega0, theta_ref=ref.angle_rad, theta_ref_dot=ref.rate_rad_s,
            u_request=out.voltage_v, u_applied=applied_voltage(out.voltage_v, realism),
            z1=out.z1_rad, z2=out.z2_rad_s, eta_hat=out.eta_hat,
            bound_low=ref.bound_low_rad, bound_high=ref.bound_high_rad,
            envelope_low=ref.envelope_low_rad, envelope_high=ref.envelope_high_rad,
            command_timeout=False, end_stop_contact=on_end_stop(theta0, realism),
            impact_speed=period_impact,
        )  # fmt: skip
        if final:
            break
        if not (math.isfinite(theta) and math.isfinite(omega)):  # the row above is the last finite one
            abort = Abort.plant_diverged(t_tick, scenario.control_period_s, theta, omega)
            break
    completed = abort is None and tick == scenario.ticks
    return SimulationResult(recorder.trace(), state.barrier_exits, completed, abort)
