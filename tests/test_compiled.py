"""The compiled plant, law and simulate loop equal the pure-Python reference bit for bit.

Bit for bit means the float64 bit patterns: -0.0 is not 0.0, and a NaN is compared by its bits.
"""

from __future__ import annotations

import os
import struct
import subprocess
import sys
import threading
import typing
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

import hil.offline.simulate
from controller import compiled as law_kernels
from controller import laws
from controller.params import LAWS, ControllerParams, NominalModel, PidGains, load_controller_params
from emulator.model import compiled as plant_kernels
from emulator.model import plant
from emulator.model.params import PlantParams, Realism
from emulator.model.period import PeriodIntegrator, integrate_period
from emulator.scenario import Scenario, load_scenario
from emulator.trace import COLUMNS, TraceRow
from etcs_common.signals import Measurement, Reference
from hil.offline import kernel_row
from hil.offline.simulate import CHUNK_TICKS, simulate
from tests.conftest import ROOT, SCENARIOS, case, same_trace_bits

ALL_SCENARIOS = sorted(SCENARIOS.rglob("*.yaml"))


def bits(*values: float) -> tuple[bytes, ...]:
    return tuple(struct.pack("<d", float(v)) for v in values)


# ---- whole runs ----------------------------------------------------------------------------------


@pytest.mark.parametrize("path", ALL_SCENARIOS, ids=lambda p: str(p.relative_to(SCENARIOS)))
@pytest.mark.parametrize("law", LAWS)
def test_simulate_compiled_equals_reference_on_every_scenario(path: Path, law: str) -> None:
    scenario = load_scenario(path, duration_s=0.3)
    params = load_controller_params(path).with_law(law)
    for variant in (params, replace(params, sign_smoothing_rad_s=0.05)):
        fast, slow = simulate(scenario, variant), simulate(scenario, variant, reference=True)
        assert fast.engine == "compiled" and fast.engine_note == "" and slow.engine == "reference"
        assert same_trace_bits(fast.trace.data, slow.trace.data)
        assert (fast.barrier_exits, fast.completed, fast.abort) == (slow.barrier_exits, slow.completed, slow.abort)


def test_transitions_sines_and_chunk_edges_over_whole_scenarios() -> None:
    """case2 (a transition) and case3 (a sine) to 1.5 s: several kernel calls, a transition inside one."""
    for name in ("case2", "case3", "realistic/case2"):
        path = SCENARIOS / f"{name}.yaml"
        scenario, params = load_scenario(path, duration_s=1.5), load_controller_params(path)
        assert scenario.ticks > CHUNK_TICKS
        fast, slow = simulate(scenario, params), simulate(scenario, params, reference=True)
        assert same_trace_bits(fast.trace.data, slow.trace.data) and fast.barrier_exits == slow.barrier_exits


def test_the_kernels_row_writer_puts_each_value_at_its_trace_column() -> None:
    """Both kernels' one writer; a column it left out would make simulate take the reference path (and say so)."""
    assert kernel_row.unwritten_columns() == []
    row = np.full(len(COLUMNS), 99.0)
    ref = (1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0)  # angle, rate, accel, envelope low/high, bound low/high
    kernel_row.write_row(row, 0.5, 0.25, -1.0, ref, (9.0, 10.0, 11.0, 12.0), 8.0, True, 0.125)
    want = TraceRow(
        t=0.5, theta=0.25, omega=-1.0, theta_ref=1.0, theta_ref_dot=2.0, u_request=9.0, u_applied=8.0, z1=10.0,
        z2=11.0, eta_hat=12.0, bound_low=6.0, bound_high=7.0, envelope_low=4.0, envelope_high=5.0,
        command_timeout=0.0, end_stop_contact=1.0, impact_speed=0.125, faults_active=0.0, ecu_fail_safe=np.nan,
    )  # fmt: skip
    assert bits(*row) == bits(*want)


def test_a_diverging_plant_aborts_the_same_way() -> None:
    scenario, params = case("case1")
    # Built past the rules on purpose (a YAML file cannot say this): the state overflows at once.
    params_broken = replace(scenario.plant.params, inertia_kg_m2=1e-300)
    broken = replace(scenario, plant=replace(scenario.plant, params=params_broken))
    fast, slow = simulate(broken, params), simulate(broken, params, reference=True)
    assert fast.abort is not None and fast.abort == slow.abort and not fast.completed and not slow.completed
    assert same_trace_bits(fast.trace.data, slow.trace.data) and len(fast.trace) == 1


class StopAfter(threading.Event):
    """An event that reads as set from its ``calls``-th look on (a signal that arrives mid-run)."""

    def __init__(self, calls: int) -> None:
        super().__init__()
        self.calls = calls

    def is_set(self) -> bool:
        self.calls -= 1
        return self.calls < 0


@pytest.mark.parametrize("looks", [0, 1, 2])
def test_a_stopped_run_ends_with_the_final_row_of_the_tick_it_stopped_at(looks: int) -> None:
    """Stopped: the trace is the full run's up to that tick, whose row has no integration after it (impact 0)."""
    scenario, params = case("case2")  # 5 000 periods: several kernel calls
    full = simulate(scenario, params).trace.data
    stopped = simulate(scenario, params, stop=StopAfter(looks))
    tick = looks * CHUNK_TICKS  # the compiled loop looks at the event once per kernel call
    assert not stopped.completed and stopped.abort is None and len(stopped.trace) == tick + 1
    expected = full[: tick + 1].copy()
    expected[-1, COLUMNS.index("impact_speed")] = 0.0
    assert same_trace_bits(stopped.trace.data, expected)
    reference = simulate(scenario, params, stop=StopAfter(tick), reference=True)  # looks once per tick
    assert same_trace_bits(reference.trace.data, stopped.trace.data)


def test_without_numba_the_reference_path_runs_and_says_so(monkeypatch: pytest.MonkeyPatch) -> None:
    scenario, params = case("case1")
    scenario = replace(scenario, duration_s=0.05)
    compiled = simulate(scenario, params)
    assert compiled.engine == "compiled"
    with monkeypatch.context() as patch:
        patch.setattr(hil.offline.simulate, "NUMBA_MISSING", "numba is not available (No module named 'numba')")
        hil.offline.simulate._compiled_kernel.cache_clear()
        try:
            result = simulate(scenario, params)
        finally:
            hil.offline.simulate._compiled_kernel.cache_clear()  # no later test may find "numba missing" cached
    assert result.engine == "reference" and result.engine_note.startswith("numba is not available")
    assert same_trace_bits(result.trace.data, compiled.trace.data)
    assert simulate(scenario, params).engine == "compiled"


def test_the_compiled_kernels_are_cached_on_disk(tmp_path: Path) -> None:
    """First process compiles and writes the cache, the second loads it (NUMBA_CACHE_DIR: a fresh place)."""
    code = (
        "import time; t = time.perf_counter()\n"
        "from tests.conftest import case\nfrom hil.offline.simulate import simulate\n"
        "s, p = case('case1'); r = simulate(s, p)\n"
        "print(r.engine, round(time.perf_counter() - t, 3))\n"
    )
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path)}
    runs = [
        subprocess.run(
            [sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300, check=False
        )
        for _ in range(2)
    ]
    for run in runs:
        assert run.returncode == 0 and run.stderr == "", run.stderr
        assert run.stdout.startswith("compiled ")
    cached = {p.name for p in tmp_path.rglob("*.nbi")}
    assert any(name.startswith("simulate._build_kernel") for name in cached), cached


def _python(code: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300,
                          check=False)  # fmt: skip


def test_numba_starts_without_scipy_and_scipy_and_linear_algebra_work_after() -> None:
    """etcs_common.jit keeps scipy out of numba's start (0.3-0.45 s), and nothing of scipy or numba's linalg breaks."""
    code = (
        "import sys\nimport numpy as np\nimport etcs_common.jit as jit\n"
        "print('scipy' in sys.modules)\n"
        "from tests.conftest import case\nfrom hil.offline.simulate import simulate\n"
        "s, p = case('case1'); print(simulate(s, p).engine, 'scipy' in sys.modules)\n"
        "import scipy.linalg\nprint(float(scipy.linalg.solve([[2.0, 0.0], [0.0, 4.0]], [2.0, 2.0])[1]))\n"
        "solve = jit.numba.njit(lambda a, b: np.linalg.solve(a, b))\n"
        "print(float(solve(np.array([[2.0, 0.0], [0.0, 4.0]]), np.array([2.0, 2.0]))[1]))\n"
        "dot = jit.numba.njit(lambda a, b: np.dot(a, b))\n"
        "print(float(dot(np.array([1.0, 2.0]), np.array([3.0, 4.0]))))\n"
    )
    run = _python(code)
    assert run.returncode == 0, run.stderr
    assert run.stdout.split("\n") == ["False", "compiled False", "0.5", "0.5", "11.0", ""]


def test_numba_imported_after_scipy_leaves_scipy_as_it_was() -> None:
    run = _python("import sys, scipy.linalg\nimport etcs_common.jit\n"
                  "print(sys.modules['scipy'] is not None, 'scipy.linalg' in sys.modules)\n")  # fmt: skip
    assert (run.returncode, run.stdout) == (0, "True True\n"), run.stderr


# ---- the pieces, on drawn inputs ----------------------------------------------------------------

finite = st.floats(-1e3, 1e3, allow_nan=False)
# Angles and rates where the plant's branches are: around theta_0, the end stops, and zero speed.
angles = st.one_of(st.floats(-0.2, 1.8), st.sampled_from([0.0, -0.0, 0.0349, np.pi / 2, 1e-12, -1e-12]))
rates = st.one_of(st.floats(-200.0, 200.0), st.floats(-2e-3, 2e-3), st.sampled_from([0.0, -0.0, 1e-3, -1e-3, 5e-4]))
special = st.sampled_from([float("nan"), float("inf"), -float("inf"), 1e300, -1e300])


ANY_TORQUE_CONSTANT = st.floats(0, 0.05)


@st.composite
def plant_params(draw: st.DrawFn, torque_constants: st.SearchStrategy[float] = ANY_TORQUE_CONSTANT) -> PlantParams:
    return PlantParams(
        friction_viscous_nm_s_per_rad=draw(st.floats(0, 1e-2)),
        friction_coulomb_nm=draw(st.sampled_from([0.0, 0.0048]) | st.floats(0, 0.1)),
        spring_stiffness_nm_per_rad=draw(st.floats(0, 0.5)),
        limp_home_angle_rad=draw(st.floats(-0.1, 0.5)),
        airflow_torque_nm=draw(st.floats(-0.1, 0.1)),
        gear_ratio=draw(st.floats(1, 40)),
        back_emf_v_s_per_rad=draw(st.floats(0, 0.05)),
        resistance_ohm=draw(st.floats(0.5, 10)),
        torque_constant_nm_per_a=draw(torque_constants),
        inertia_kg_m2=draw(st.floats(1e-5, 1e-2)),
        motor_damping_nm_s_per_rad=draw(st.floats(0, 1e-4)),
        spring_preload_nm=draw(st.floats(0, 0.3)),
        preload_band_rad=draw(st.sampled_from([0.0, 0.001]) | st.floats(0, 0.1)),
    )


@st.composite
def plant_models(draw: st.DrawFn) -> plant.PlantModel:
    low = draw(st.floats(-0.1, 0.5))
    realism = Realism(
        supply_saturation=draw(st.booleans()),
        supply_voltage_v=draw(st.floats(1, 60)),
        end_stops=draw(st.booleans()),
        end_stop_low_rad=low,
        end_stop_high_rad=low + draw(st.floats(0.1, 2.0)),
        end_stop_restitution=draw(st.sampled_from([0.0, 1.0]) | st.floats(0, 1)),
        stiction=draw(st.booleans()),
        stiction_speed_rad_s=draw(st.floats(1e-4, 1e-2)),
        stiction_time_constant_s=draw(st.floats(1e-4, 1e-2)),
    )
    disturbance = plant.Disturbance(
        draw(st.floats(-100, 100)), draw(st.floats(0, 100)), draw(st.floats(-10, 10)), draw(st.floats(-10, 10))
    )
    profile = draw(st.sampled_from(["paper", "realistic"]))
    return plant.PlantModel(draw(plant_params()), profile, realism, disturbance)


@settings(max_examples=400, deadline=None)
@given(model=plant_models(), t=st.floats(0, 100), theta=angles, omega=rates, volts=finite, h=st.floats(1e-6, 1e-3))
def test_substep_equals_the_reference(
    model: plant.PlantModel, t: float, theta: float, omega: float, volts: float, h: float
) -> None:
    c = plant_kernels.plant_constants(model)
    theta_r, omega_r, applied_r, impact = plant.substep(t, theta, omega, volts, h, model)
    theta_c, omega_c, applied_c, speed_c, high_c = plant_kernels.substep(c, t, theta, omega, volts, h)
    assert bits(theta_c, omega_c, applied_c, speed_c) == bits(theta_r, omega_r, applied_r, impact.speed_rad_s)
    assert high_c == impact.at_high_stop
    assert bits(*plant_kernels.derivatives(c, t, theta, omega, volts)) == bits(
        *plant.derivatives(t, theta, omega, volts, model)
    )
    assert plant_kernels.on_end_stop(c, theta) == plant.on_end_stop(theta, model.realism)


@settings(max_examples=200, deadline=None)
@given(
    model=plant_models(),
    before=angles | special,
    theta=angles | special,
    omega=rates | special,
    volts=finite | special,
)
def test_end_stops_and_supply_equal_the_reference_on_any_value(
    model: plant.PlantModel, before: float, theta: float, omega: float, volts: float
) -> None:
    c = plant_kernels.plant_constants(model)
    theta_r, omega_r, impact = plant.apply_end_stops(before, theta, omega, model.realism)
    theta_c, omega_c, speed_c, high_c = plant_kernels.apply_end_stops(c, before, theta, omega)
    assert bits(theta_c, omega_c, speed_c) == bits(theta_r, omega_r, impact.speed_rad_s)
    assert high_c == impact.at_high_stop
    assert bits(plant_kernels.applied_voltage(c, volts)) == bits(plant.applied_voltage(volts, model.realism))


@st.composite
def controller_params(draw: st.DrawFn) -> ControllerParams:
    return ControllerParams(
        law=draw(st.sampled_from(LAWS)),
        k1=draw(st.floats(1e-3, 1e4)),
        k2=draw(st.floats(1e-3, 1e4)),
        gamma=draw(st.floats(1e-3, 1e3)),
        eta_hat_initial=draw(st.floats(0, 100)),
        sign_smoothing_rad_s=draw(st.sampled_from([0.0, 0.05]) | st.floats(0, 10)),
        output_limit_v=draw(st.sampled_from([float("inf"), 12.0]) | st.floats(0.1, 1000)),
        barrier_margin=draw(st.floats(1e-6, 0.5)),
        # k_t = 0 gives g = 0, a division by zero in the reference as well
        model=NominalModel(draw(st.sampled_from(["paper", "realistic"])), draw(plant_params(st.floats(1e-3, 0.05)))),
        pid=PidGains(draw(st.floats(0, 1e3)), draw(st.floats(0, 1e4)), draw(st.floats(0, 10))),
    )


@st.composite
def references(draw: st.DrawFn) -> Reference:
    """Any target and envelope inside bounds (k_a1, k_b1 > 0), as the scenario loader allows."""
    env_low = draw(st.floats(-0.5, 1.5))
    env_high = env_low + draw(st.floats(0, 0.5))
    angle = draw(st.floats(env_low, env_high))
    return Reference(
        angle, draw(finite), draw(st.floats(-1e5, 1e5)), env_low, env_high,
        env_low - draw(st.floats(1e-3, 0.5)), env_high + draw(st.floats(1e-3, 0.5)),
    )  # fmt: skip


@settings(max_examples=500, deadline=None)
@given(
    params=controller_params(),
    ref=references(),
    theta=angles,
    omega=rates,
    state=st.builds(laws.LawState, st.floats(0, 100), st.floats(-10, 10), st.integers(0, 10**6)),
    dt=st.floats(1e-6, 1e-2),
)
@example(  # z1 far outside the barrier set, and exactly on its edge
    params=ControllerParams(), ref=Reference(0.4, 0.0, 0.0, 0.4, 0.4, 0.0, 0.5), theta=0.9, omega=0.0,
    state=laws.LawState(), dt=1e-4,
)  # fmt: skip
@example(
    params=ControllerParams(), ref=Reference(0.4, 0.0, 0.0, 0.4, 0.4, 0.0, 0.5), theta=0.5, omega=-0.0,
    state=laws.LawState(), dt=1e-4,
)  # fmt: skip
def test_law_step_equals_the_reference(
    params: ControllerParams, ref: Reference, theta: float, omega: float, state: laws.LawState, dt: float
) -> None:
    out_r, state_r = laws.step(Measurement(theta, omega), ref, params, state, dt)
    out_c, state_c = law_kernels.law_step(
        law_kernels.law_constants(params), theta, omega, tuple(ref), law_kernels.state_tuple(state), dt
    )
    assert bits(*out_c) == bits(*out_r)
    assert bits(*state_c[:2]) == bits(state_r.eta_hat, state_r.integral_rad_s)
    assert state_c[2] == state_r.barrier_exits
    assert bits(law_kernels.nominal_f(law_kernels.law_constants(params), theta, omega)) == bits(
        laws.nominal_f(theta, omega, params)
    )


def _drawn_phase_scenario(name: str) -> Scenario:
    return load_scenario(SCENARIOS / f"{name}.yaml")


@settings(max_examples=300, deadline=None)
@given(name=st.sampled_from(["case1", "case2", "case3"]), fraction=st.floats(0, 1))
@example(name="case2", fraction=0.12)  # the transition's start, 0.6 s of 5 s
@example(name="case2", fraction=0.14)  # its end, 0.7 s
def test_reference_equals_the_scenarios(name: str, fraction: float) -> None:
    scenario = _drawn_phase_scenario(name)
    t = fraction * scenario.duration_s
    assert bits(*plant_kernels.reference(plant_kernels.phase_table(scenario), t)) == bits(*scenario.reference(t))


@settings(max_examples=300, deadline=None)
@given(
    model=plant_models(),
    t0=st.floats(0, 100),
    theta=angles,
    omega=rates,
    volts=st.lists(finite | st.sampled_from([0.0, -0.0, 1e3, -1e3]), min_size=1, max_size=20),
    h=st.floats(1e-6, 1e-3),
    stuck=st.none() | angles,
)
def test_the_period_integrator_equals_the_reference(
    model: plant.PlantModel, t0: float, theta: float, omega: float, volts: list[float], h: float, stuck: float | None
) -> None:
    packed = plant_kernels.unpack_constants(plant_kernels.packed_constants(model))
    assert packed == plant_kernels.plant_constants(model) and [type(v) for v in packed] == [
        type(v) for v in plant_kernels.plant_constants(model)
    ]
    fast = PeriodIntegrator()
    assert fast.engine == "compiled", fast.engine_note
    got = fast(t0, h, theta, omega, volts, model, stuck)
    want = integrate_period(t0, h, theta, omega, volts, model, stuck)
    assert bits(got.theta_rad, got.omega_rad_s, got.applied_first_v, got.applied_last_v) == bits(
        want.theta_rad, want.omega_rad_s, want.applied_first_v, want.applied_last_v
    )
    assert got.saturated == want.saturated
    assert bits(*got.impact_speeds) == bits(*want.impact_speeds)


def test_the_packed_constants_flags_are_where_unpack_reads_them() -> None:
    hints = typing.get_type_hints(plant_kernels.PlantConstants)
    flags = [i for i, name in enumerate(plant_kernels.PlantConstants._fields) if hints[name] is bool]
    assert flags == [15, 18, 20] and len(plant_kernels.PlantConstants._fields) == 24
