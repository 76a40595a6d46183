"""The throttle-body plant, paper eq. (5)/(6), as pure functions.

State: plate angle theta [rad] and rate omega [rad/s]. Input: armature voltage [V].
No I/O, no clock: time comes in as an argument. Every function takes a Python float or
numpy arrays of the same shape (one trajectory on the bus, many in a batch sweep).

Model decisions (also in the README):

* Spring: T_sp = k_sp (theta - theta_0) + k_pre sgn(theta - theta_0), and it *opposes*
  the displacement (eq. 4/5; eq. 6 writes the same thing as +k_pre sgn(theta_0 - x1)).
  Eq. (3) would use k_pre as a slope and a separate offset T_LH; Table 2 gives k_pre in
  N m, so it is the offset (the limp-home preload), as in eq. (4). Both the linear and
  the preload part pull the plate back to the limp-home angle theta_0.
  ``preload_band_rad`` > 0 replaces sgn by a linear ramp of that width (a compliant
  limp-home stop); 0 keeps the exact sgn.
* Friction: viscous k_f and Coulomb k_tf sgn(omega). At zero speed the paper's sgn(0) = 0
  gives no holding torque. With ``stiction`` on (realistic), a Karnopp model holds the
  plate while |omega| < stiction_speed and the other torques stay within k_tf, and damps
  the residual speed with ``stiction_time_constant_s``; beyond that it slips at k_tf.
* Gear ratio: see :meth:`PlantParams.torque_per_volt` (paper n^2 k_t / R_a vs. physical
  n k_t / R_a on the input; n^2 on back-EMF and motor damping in both).
* T_d (air-flow torque) is a constant closing load; d(t) is added to the acceleration
  as in eq. (6) [rad/s^2].
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from emulator._elementwise import Num, clip, clip_abs, select, sign
from emulator.params import PlantParams, PlantProfile, Realism
from etcs_common.config import param


@dataclass(frozen=True)
class Disturbance:
    """d(t) = amplitude cos(angular_frequency t + phase) + offset [rad/s^2] (paper: 0.1 cos t)."""

    amplitude_rad_s2: float = param(0.0, ge=-1e4, le=1e4)
    angular_frequency_rad_s: float = param(1.0, ge=0, le=1e5)
    phase_rad: float = param(0.0, ge=-1e3, le=1e3)
    offset_rad_s2: float = param(0.0, ge=-1e4, le=1e4)

    def at(self, t: Num) -> Num:
        cos = np.cos if isinstance(t, np.ndarray) else math.cos
        return self.amplitude_rad_s2 * cos(self.angular_frequency_rad_s * t + self.phase_rad) + self.offset_rad_s2


@dataclass(frozen=True)
class PlantModel:
    """Everything the derivatives need, with the derived coefficients computed once."""

    params: PlantParams
    profile: PlantProfile
    realism: Realism
    disturbance: Disturbance

    def __post_init__(self) -> None:
        p = self.params
        object.__setattr__(self, "inv_inertia", 1.0 / p.inertia_kg_m2)
        object.__setattr__(self, "torque_per_volt", p.torque_per_volt(self.profile))
        object.__setattr__(self, "damping", p.damping_nm_s_per_rad())
        object.__setattr__(self, "stiction_on", self.realism.stiction and p.friction_coulomb_nm > 0)

    # Set in __post_init__ (frozen dataclass); declared for type checkers.
    inv_inertia: float = field(init=False, repr=False, default=0.0)
    torque_per_volt: float = field(init=False, repr=False, default=0.0)
    damping: float = field(init=False, repr=False, default=0.0)
    stiction_on: bool = field(init=False, repr=False, default=False)


class PlantState(NamedTuple):
    theta_rad: float
    omega_rad_s: float


def spring_torque(theta: Num, params: PlantParams) -> Num:
    """T_sp of eq. (4): the torque the return spring exerts *against* the displacement."""
    offset = theta - params.limp_home_angle_rad
    band = params.preload_band_rad
    preload = clip(offset / band, -1.0, 1.0) if band > 0 else sign(offset)
    return params.spring_stiffness_nm_per_rad * offset + params.spring_preload_nm * preload


def driving_torque(t: Num, theta: Num, omega: Num, voltage: Num, model: PlantModel) -> Num:
    """Net plate torque from everything but Coulomb/static friction [N m], d(t) included."""
    p = model.params
    return (
        model.torque_per_volt * voltage
        - spring_torque(theta, p)
        - model.damping * omega
        - p.airflow_torque_nm
        + p.inertia_kg_m2 * model.disturbance.at(t)
    )


def derivatives(t: Num, theta: Num, omega: Num, voltage: Num, model: PlantModel) -> tuple[Num, Num]:
    """(d theta/dt, d omega/dt) of eq. (5)/(6) with the friction decision above."""
    drive = driving_torque(t, theta, omega, voltage, model)
    k_tf = model.params.friction_coulomb_nm
    if not model.stiction_on:
        return omega, (drive - k_tf * sign(omega)) * model.inv_inertia
    realism = model.realism
    slipping = (drive - k_tf * sign(omega)) * model.inv_inertia
    # Stuck: friction cancels the drive (up to k_tf) and bleeds off the residual speed.
    hold = drive + model.params.inertia_kg_m2 * omega / realism.stiction_time_constant_s
    stuck = (drive - clip_abs(hold, k_tf)) * model.inv_inertia
    return omega, select(abs(omega) < realism.stiction_speed_rad_s, stuck, slipping)


def rk4_step(t: Num, theta: Num, omega: Num, voltage: Num, h: float, model: PlantModel) -> tuple[Num, Num]:
    """One classical Runge-Kutta step of length h with the voltage held constant."""
    half = 0.5 * h
    a_th, a_om = derivatives(t, theta, omega, voltage, model)
    b_th, b_om = derivatives(t + half, theta + half * a_th, omega + half * a_om, voltage, model)
    c_th, c_om = derivatives(t + half, theta + half * b_th, omega + half * b_om, voltage, model)
    d_th, d_om = derivatives(t + h, theta + h * c_th, omega + h * c_om, voltage, model)
    sixth = h / 6.0
    return (
        theta + sixth * (a_th + 2.0 * (b_th + c_th) + d_th),
        omega + sixth * (a_om + 2.0 * (b_om + c_om) + d_om),
    )


class Impact(NamedTuple):
    """An end-stop contact that happened during a step (speed 0 = none)."""

    speed_rad_s: float
    at_high_stop: bool


NO_IMPACT = Impact(0.0, False)


def apply_end_stops(theta: float, omega: float, realism: Realism) -> tuple[float, float, Impact]:
    """Keep the plate between the mechanical stops; a crossing is an impact.

    The plate is put back on the stop and rebounds with ``end_stop_restitution`` times
    the impact speed (0 = it stays on the stop). Resting on a stop (speed 0) is not an
    impact.
    """
    if not realism.end_stops:
        return theta, omega, NO_IMPACT
    if theta < realism.end_stop_low_rad:
        impact = Impact(-omega, False) if omega < 0 else NO_IMPACT
        return realism.end_stop_low_rad, max(-omega * realism.end_stop_restitution, 0.0), impact
    if theta > realism.end_stop_high_rad:
        impact = Impact(omega, True) if omega > 0 else NO_IMPACT
        return realism.end_stop_high_rad, min(-omega * realism.end_stop_restitution, 0.0), impact
    return theta, omega, NO_IMPACT


def applied_voltage(request_v: float, realism: Realism) -> float:
    """The armature voltage the H-bridge can actually apply from the supply."""
    if realism.supply_saturation:
        return clip(request_v, -realism.supply_voltage_v, realism.supply_voltage_v)
    return request_v


def motor_current_a(voltage: float, omega: float, params: PlantParams) -> float:
    """Armature current (inductance neglected, as in the paper): (E_a - k_b n omega) / R_a."""
    return (voltage - params.back_emf_v_s_per_rad * params.gear_ratio * omega) / params.resistance_ohm


def stored_energy_j(theta: Num, omega: Num, params: PlantParams) -> Num:
    """Kinetic plus spring energy; with no input, no load and no disturbance it only falls."""
    offset = theta - params.limp_home_angle_rad
    if params.preload_band_rad > 0:
        band = params.preload_band_rad
        inside = abs(offset) <= band
        preload_energy = select(
            inside, 0.5 * offset * offset / band, abs(offset) - 0.5 * band
        )
    else:
        preload_energy = abs(offset)
    return (
        0.5 * params.inertia_kg_m2 * omega * omega
        + 0.5 * params.spring_stiffness_nm_per_rad * offset * offset
        + params.spring_preload_nm * preload_energy
    )


def substep(
    t: float, theta: float, omega: float, request_v: float, h: float, model: PlantModel
) -> tuple[float, float, float, Impact]:
    """One integration step as the rig does it: supply saturation, RK4, end stops.

    Returns (theta, omega, applied voltage, impact).
    """
    voltage = applied_voltage(request_v, model.realism)
    theta, omega = rk4_step(t, theta, omega, voltage, h, model)
    theta, omega, impact = apply_end_stops(theta, omega, model.realism)
    return theta, omega, voltage, impact


def on_end_stop(theta: float, realism: Realism) -> bool:
    return realism.end_stops and (theta <= realism.end_stop_low_rad or theta >= realism.end_stop_high_rad)
