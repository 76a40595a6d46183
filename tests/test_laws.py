"""Control laws: the barrier holds on the paper's cases, under mismatch, and alpha1_dot is exact."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from controller import laws
from controller.params import ControllerParams, NominalModel
from emulator.model.params import PlantParams
from etcs_common.signals import Measurement, Reference
from hil.offline.simulate import simulate
from tests.conftest import CASES, SCENARIOS, case


def error_margins(trace) -> tuple[float, float]:
    """Smallest distance of z1 to -k_a1 and to k_b1 over the run."""
    k_a1 = trace["envelope_low"] - trace["bound_low"]
    k_b1 = trace["bound_high"] - trace["envelope_high"]
    return float(np.min(trace["z1"] + k_a1)), float(np.min(k_b1 - trace["z1"]))


@pytest.mark.parametrize("name", CASES)
@pytest.mark.parametrize("variant", ["paper", "realistic"])
def test_ablf_error_stays_inside_the_barrier(name: str, variant: str) -> None:
    if variant == "realistic":
        from controller.params import load_controller_params
        from emulator.scenario import load_scenario

        path = SCENARIOS / "realistic" / f"{name}.yaml"
        scenario, params = load_scenario(path), load_controller_params(path)
    else:
        scenario, params = case(name)
    result = simulate(scenario, params)
    below, above = error_margins(result.trace)
    assert below > 0 and above > 0, (below, above)
    assert result.barrier_exits == 0
    theta = result.trace["theta"]
    assert np.all((theta > result.trace["bound_low"]) & (theta < result.trace["bound_high"]))
    assert abs(result.trace["z1"][-1]) < 2e-3  # it also tracks


def test_alpha1_dot_is_the_time_derivative_of_alpha1() -> None:
    """Along a smooth trajectory, the analytic d(alpha1)/dt matches a central difference."""
    for law in ("ablf", "qlf"):
        params = ControllerParams(law=law)  # type: ignore[arg-type]
        h = 1e-6

        def state(t: float) -> tuple[Measurement, Reference]:
            theta = 0.3 + 0.05 * math.sin(7 * t)
            omega = 0.35 * math.cos(7 * t)
            ref_angle = 0.4 + 0.1 * math.sin(2 * t)
            ref = Reference(ref_angle, 0.2 * math.cos(2 * t), -0.4 * math.sin(2 * t), 0.3, 0.5, 0.0, 0.65)
            return Measurement(theta, omega), ref

        for t in (0.1, 0.37, 1.2):
            alpha_minus = laws.virtual_control(*state(t - h), params)[0]
            alpha_plus = laws.virtual_control(*state(t + h), params)[0]
            numeric = (alpha_plus - alpha_minus) / (2 * h)
            analytic = laws.virtual_control(*state(t), params)[1]
            assert analytic == pytest.approx(numeric, rel=1e-6, abs=1e-6), (law, t)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    name=st.sampled_from(CASES),
    start=st.floats(0.02, 0.98),
    omega0=st.floats(-1.0, 1.0),
    mismatch=st.lists(st.floats(0.9, 1.1), min_size=6, max_size=6),
)
def test_ablf_barrier_holds_for_random_starts_and_mismatch(name, start, omega0, mismatch) -> None:
    """Any start inside the barrier set and +-10 % error on the true plant: z1 never leaves it."""
    scenario, params = case(name)
    ref = scenario.reference(0.0)
    k_a1, k_b1 = laws.error_limits(ref)
    theta0 = ref.angle_rad - k_a1 + start * (k_a1 + k_b1)
    true = scenario.plant.params
    true = replace(
        true,
        spring_stiffness_nm_per_rad=true.spring_stiffness_nm_per_rad * mismatch[0],
        spring_preload_nm=true.spring_preload_nm * mismatch[1],
        friction_coulomb_nm=true.friction_coulomb_nm * mismatch[2],
        inertia_kg_m2=true.inertia_kg_m2 * mismatch[3],
        torque_constant_nm_per_a=true.torque_constant_nm_per_a * mismatch[4],
        resistance_ohm=true.resistance_ohm * mismatch[5],
    )
    scenario = replace(
        scenario,
        duration_s=0.4,
        initial_state=replace(scenario.initial_state, theta_rad=theta0, omega_rad_s=omega0),
        plant=replace(scenario.plant, params=true),
    )
    result = simulate(scenario, params)
    below, above = error_margins(result.trace)
    assert below > 0 and above > 0, (below, above)


def test_qlf_and_pid_track_on_the_paper_plant() -> None:
    scenario, params = case("case1")
    for law in ("qlf", "pid"):
        trace = simulate(scenario, params.with_law(law)).trace
        assert abs(trace["z1"][-1]) < 1e-3, law


def test_output_is_limited_to_the_supply() -> None:
    scenario, params = case("case2")
    params = replace(params, output_limit_v=2.0)
    trace = simulate(replace(scenario, duration_s=0.2), params.with_law("qlf")).trace
    assert np.max(np.abs(trace["u_request"])) == pytest.approx(2.0)


def test_sign_smoothing_removes_chattering() -> None:
    scenario, params = case("case1")
    rough = simulate(scenario, params).trace["u_request"]
    smooth = simulate(scenario, replace(params, sign_smoothing_rad_s=0.05)).trace["u_request"]
    late = slice(500, None)
    assert np.std(np.diff(smooth[late])) < np.std(np.diff(rough[late]))


def test_eta_hat_adapts_monotonically() -> None:
    scenario, params = case("case3")
    eta = simulate(scenario, params).trace["eta_hat"]
    assert eta[0] == 0.0 and np.all(np.diff(eta) >= 0) and eta[-1] > 0


def test_leaving_the_barrier_is_counted_not_a_crash() -> None:
    params = ControllerParams()
    ref = Reference(0.4, 0.0, 0.0, 0.4, 0.4, 0.0, 0.5)
    out, state = laws.step(Measurement(0.55, 0.0), ref, params, laws.initial_state(params), 1e-3)
    assert state.barrier_exits == 1 and math.isfinite(out.voltage_v) and out.voltage_v < 0


def test_paper_gain_in_the_ecu_on_a_real_throttle_fails() -> None:
    """The consequence of eq. (5)'s n^2: an ECU designed on it barely drives a physical throttle."""
    from controller.params import load_controller_params
    from emulator.scenario import load_scenario

    path = SCENARIOS / "realistic" / "case1.yaml"
    scenario, params = load_scenario(path), load_controller_params(path)
    wrong = replace(params, model=NominalModel(profile="paper", params=PlantParams(preload_band_rad=0.001)))
    good = simulate(scenario, params).trace
    bad = simulate(scenario, wrong).trace
    assert abs(good["z1"][-1]) < 1e-3
    assert abs(bad["z1"][-1]) > 0.1  # 17x too little voltage: it never reaches the target
