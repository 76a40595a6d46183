"""The plant: limp-home, convergence order, dissipation, stiction, end stops, profiles."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from emulator.model.params import IDEAL, PlantParams, Realism, SensorConfig
from emulator.model.plant import (
    Disturbance,
    PlantModel,
    applied_voltage,
    derivatives,
    rk4_step,
    spring_torque,
    stored_energy_j,
    substep,
)
from emulator.model.sensors import angle_from_tps, tps_voltages

PARAMS = PlantParams()
THETA0 = PARAMS.limp_home_angle_rad


def run(model: PlantModel, theta: float, omega: float, volts: float, seconds: float, h: float = 1e-4):
    steps = round(seconds / h)
    for k in range(steps):
        theta, omega, _, _ = substep(k * h, theta, omega, volts, h, model)
    return theta, omega


@pytest.mark.parametrize("profile", ["paper", "realistic"])
@pytest.mark.parametrize("start", [0.6, 0.01, 1.4])
@pytest.mark.parametrize("realism", [IDEAL, Realism()], ids=["ideal", "realistic"])
def test_zero_volts_returns_to_limp_home(profile: str, start: float, realism: Realism) -> None:
    model = PlantModel(PARAMS, profile, realism, Disturbance())  # type: ignore[arg-type]
    theta, omega = run(model, start, 0.0, 0.0, 1.5)
    assert abs(theta - THETA0) < 1e-4
    assert abs(omega) < 0.05


def test_spring_pulls_toward_limp_home() -> None:
    for theta in (0.0, 0.02, 0.05, 0.8, 1.5):
        torque = spring_torque(theta, PARAMS)
        assert math.copysign(1, torque) == math.copysign(1, theta - THETA0)  # T_sp opposes the displacement
    model = PlantModel(PARAMS, "paper", IDEAL, Disturbance())
    assert derivatives(0.0, 0.8, 0.0, 0.0, model)[1] < 0
    assert derivatives(0.0, 0.01, 0.0, 0.0, model)[1] > 0


def test_rk4_converges_at_fourth_order_on_a_smooth_stretch() -> None:
    # theta stays above theta_0 and omega above 0: no sign switch inside the horizon.
    model = PlantModel(PARAMS, "realistic", IDEAL, Disturbance(0.1, 1.0))
    horizon, theta0, omega0, volts = 0.02, 0.5, 1.0, 3.0

    def final(h: float) -> float:
        theta, omega = theta0, omega0
        for k in range(round(horizon / h)):
            theta, omega = rk4_step(k * h, theta, omega, volts, h, model)
            assert omega > 0.5
        return theta

    reference = final(1e-5)
    errors = [abs(final(h) - reference) for h in (2e-3, 1e-3, 5e-4)]
    ratios = [errors[0] / errors[1], errors[1] / errors[2]]
    assert all(12 < r < 20 for r in ratios), (errors, ratios)  # 2^4 = 16


def test_unforced_energy_never_increases() -> None:
    params = replace(PARAMS, airflow_torque_nm=0.0, preload_band_rad=0.002)
    model = PlantModel(params, "realistic", IDEAL, Disturbance())
    theta, omega, h = 0.9, 0.0, 1e-4
    energies = [stored_energy_j(theta, omega, params)]
    for k in range(5000):
        theta, omega = rk4_step(k * h, theta, omega, 0.0, h, model)
        energies.append(stored_energy_j(theta, omega, params))
    steps = np.diff(energies)
    assert steps.max() <= 1e-9 * energies[0]
    assert energies[-1] < 0.01 * energies[0]


def test_exact_sgn_preload_chatters_only_within_a_few_microradians() -> None:
    # With the paper's exact sgn, a fixed-step integrator steps across theta_0 back and
    # forth (a discrete sliding mode); the energy it injects there stays tiny.
    params = replace(PARAMS, airflow_torque_nm=0.0)
    model = PlantModel(params, "realistic", IDEAL, Disturbance())
    theta, omega, h = 0.9, 0.0, 1e-4
    e0 = stored_energy_j(theta, omega, params)
    for k in range(10000):
        theta, omega = rk4_step(k * h, theta, omega, 0.0, h, model)
        assert stored_energy_j(theta, omega, params) <= e0
    assert abs(theta - THETA0) < 1e-4


def test_stiction_holds_a_small_net_torque_and_sgn0_does_not() -> None:
    # At 0.5 rad the spring needs some volts to hold; 0.4 mV less than that is a net torque
    # of about 0.2 mN m, below k_tf = 4.8 mN m.
    model_stick = PlantModel(PARAMS, "realistic", Realism(), Disturbance())
    hold_torque = PARAMS.spring_stiffness_nm_per_rad * (0.5 - THETA0) + PARAMS.spring_preload_nm
    hold_torque += PARAMS.airflow_torque_nm
    volts = hold_torque / PARAMS.torque_per_volt("realistic") - 4e-4
    theta, omega = run(model_stick, 0.5, 0.0, volts, 0.5)
    assert abs(theta - 0.5) < 1e-9 and abs(omega) < 1e-9
    model_slip = PlantModel(PARAMS, "realistic", replace(Realism(), stiction=False), Disturbance())
    theta, omega = run(model_slip, 0.5, 0.0, volts, 0.5)
    # sgn(0) = 0: nothing holds it; Coulomb friction chatters around zero speed and it creeps back.
    assert theta < 0.5 - 5e-6 and omega != 0.0


def test_stiction_breaks_away_above_static_friction() -> None:
    model = PlantModel(PARAMS, "realistic", Realism(), Disturbance())
    theta, _ = run(model, 0.5, 0.0, 3.0, 0.05)
    assert theta > 0.55


def test_end_stops_count_impacts_and_hold_the_plate() -> None:
    model = PlantModel(PARAMS, "realistic", Realism(), Disturbance())
    theta, omega, h = 0.5, 0.0, 1e-4
    impacts, peak, highest = 0, 0.0, 0.0
    for k in range(5000):
        theta, omega, applied, impact = substep(k * h, theta, omega, 20.0, h, model)
        assert applied == 12.0  # supply saturation
        impacts += impact.speed_rad_s > 0
        peak = max(peak, impact.speed_rad_s)
        highest = max(highest, theta)
    assert impacts == 1 and peak > 5.0
    assert highest == pytest.approx(math.pi / 2, abs=0)
    assert omega == 0.0


def test_restitution_bounces() -> None:
    model = PlantModel(PARAMS, "realistic", replace(Realism(), end_stop_restitution=0.5), Disturbance())
    theta, omega, h = 1.5, 10.0, 1e-4
    impacts = 0
    for k in range(2000):
        theta, omega, _, impact = substep(k * h, theta, omega, 0.0, h, model)
        impacts += impact.speed_rad_s > 0
    assert impacts == 1  # one bounce, then the spring pulls it away from the stop


def test_supply_saturation_switch() -> None:
    assert applied_voltage(20.0, Realism()) == 12.0
    assert applied_voltage(-20.0, Realism()) == -12.0
    assert applied_voltage(20.0, IDEAL) == 20.0


def test_gear_ratio_enters_the_input_once_in_the_realistic_profile() -> None:
    paper, real = PARAMS.torque_per_volt("paper"), PARAMS.torque_per_volt("realistic")
    assert paper / real == pytest.approx(PARAMS.gear_ratio)
    assert real == pytest.approx(16.95 * 0.016 / 2.8)
    # Back-EMF damping is n^2 k_b k_t / R_a in both profiles.
    assert PARAMS.damping_nm_s_per_rad() == pytest.approx(16.95**2 * (1.6e-6 + 0.016 * 0.016 / 2.8) + 4e-4)


@settings(max_examples=60, deadline=None)
@given(
    theta=st.floats(-0.2, 1.8),
    omega=st.floats(-50, 50),
    volts=st.floats(-15, 15),
    t=st.floats(0, 10),
    profile=st.sampled_from(["paper", "realistic"]),
    stiction=st.booleans(),
)
def test_batch_integration_matches_one_at_a_time(theta, omega, volts, t, profile, stiction) -> None:
    model = PlantModel(PARAMS, profile, replace(Realism(), stiction=stiction), Disturbance(0.1, 1.0))
    arrays = rk4_step(np.array([t, t]), np.array([theta, 0.3]), np.array([omega, 0.0]), np.array([volts, 1.0]),
                      1e-4, model)  # fmt: skip
    scalar = rk4_step(t, theta, omega, volts, 1e-4, model)
    assert arrays[0][0] == pytest.approx(scalar[0], rel=1e-12, abs=1e-12)
    assert arrays[1][0] == pytest.approx(scalar[1], rel=1e-12, abs=1e-9)


def test_tps_tracks_are_redundant_and_quantised() -> None:
    config = SensorConfig()
    lsb = config.reference_v / ((1 << config.adc_bits) - 1)
    previous = None
    for theta in np.linspace(0, math.pi / 2, 50):
        reading = tps_voltages(float(theta), config)
        assert reading.tps1_v + reading.tps2_v == pytest.approx(config.reference_v, abs=1.01 * lsb)
        assert reading.tps1_v / lsb == pytest.approx(round(reading.tps1_v / lsb), abs=1e-9)
        assert angle_from_tps(reading, config) == pytest.approx(theta, abs=2 * lsb / 4.0 * math.pi / 2)
        if previous is not None:
            assert reading.tps1_v > previous.tps1_v and reading.tps2_v < previous.tps2_v
        previous = reading
    assert tps_voltages(0.0, config).tps1_v == pytest.approx(0.5, abs=lsb)
    assert tps_voltages(math.pi / 2, config).tps1_v == pytest.approx(4.5, abs=lsb)


def test_tps_noise_is_seeded() -> None:
    config = SensorConfig(noise_v_rms=0.01)
    a = [tps_voltages(0.4, config, np.random.default_rng(7)) for _ in range(3)]
    b = [tps_voltages(0.4, config, np.random.default_rng(7)) for _ in range(3)]
    assert a == b
    assert tps_voltages(0.4, config, np.random.default_rng(8)) != a[0]
