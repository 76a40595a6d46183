"""The throttle-body plant, paper eq. (5)/(6), as pure functions.

State: plate angle theta [rad] and rate omega [rad/s]. Input: armature voltage [V].
No I/O, no clock: time comes in as an argument. Every function takes a Python float or
numpy arrays of the same shape (one trajectory on the bus, many in a batch sweep).

Model decisions (also in docs/model-decisions.md):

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
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from emulator.model.params import PlantParams, PlantProfile, Realism
from etcs_common.config import param


@dataclass(frozen=True)
class Disturbance:
    """d(t) = amplitude cos(angular_frequency t + phase) + offset [rad/s^2] (paper: 0.1 cos t)."""

    # |d| up to 1e4 rad/s^2: 100x what the paper's motor can answer (g*12 V ~ 1.7e4 paper, ~1e3 realistic)
    amplitude_rad_s2: float = param(0.0, ge=-1e4, le=1e4, unit="rad/s^2")
    angular_frequency_rad_s: float = param(1.0, ge=0, le=1e5, unit="rad/s")
    phase_rad: float = param(0.0, ge=-1e3, le=1e3, unit="rad")
    offset_rad_s2: float = param(0.0, ge=-1e4, le=1e4, unit="rad/s^2")

    def at(self, t: Num) -> Num:
        cos = np.cos if isinstance(t, np.ndarray) else math.cos
        return self.amplitude_rad_s2 * cos(self.angular_frequency_rad_s * t + self.phase_rad) + self.offset_rad_s2


#: A float (one trajectory) or a numpy array (a batch), elementwise.
Num = Any

Derivatives = Callable[[Num, Num, Num, Num], tuple[Num, Num]]


@dataclass(frozen=True)
class PlantModel:
    """Everything the derivatives need; the derivative functions are built once from it."""

    params: PlantParams
    profile: PlantProfile
    realism: Realism
    disturbance: Disturbance

    # Built in __post_init__ (frozen dataclass): one for floats, one for numpy arrays.
    scalar_derivatives: Derivatives = field(init=False, repr=False, compare=False)
    array_derivatives: Derivatives = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        scalar = _make_derivatives(self, sign=_sign_float, clip=_clip_float, select=_select_float, cos=math.cos)
        array = _make_derivatives(self, sign=np.sign, clip=np.clip, select=np.where, cos=np.cos)
        object.__setattr__(self, "scalar_derivatives", scalar)
        object.__setattr__(self, "array_derivatives", array)


def _elementwise(x: Num) -> tuple[Callable[..., Any], Callable[..., Any], Callable[..., Any]]:
    """(sign, clip, select) for a float or for numpy arrays."""
    if isinstance(x, np.ndarray):
        return np.sign, np.clip, np.where
    return _sign_float, _clip_float, _select_float


def _sign_float(x: float) -> float:
    return (x > 0) - (x < 0)


def _clip_float(x: float, low: float, high: float) -> float:
    return low if x < low else high if x > high else x


def _select_float(condition: bool, if_true: float, if_false: float) -> float:
    return if_true if condition else if_false


def _make_derivatives(
    model: PlantModel,
    *,
    sign: Callable[..., Any],
    clip: Callable[..., Any],
    select: Callable[..., Any],
    cos: Callable[..., Any],
) -> Derivatives:
    """eq. (5)/(6) with the decisions in the module docstring, written once.

    The constants are bound as closure locals and the elementwise operations are passed
    in, so the same formula runs on floats (fast, one trajectory) and on arrays (batches).
    """
    p, d, realism = model.params, model.disturbance, model.realism
    torque_per_volt = p.torque_per_volt(model.profile)
    damping = p.damping_nm_s_per_rad()
    inv_j = 1.0 / p.inertia_kg_m2
    j = p.inertia_kg_m2
    k_sp, theta0, k_pre, t_d, k_tf = (
        p.spring_stiffness_nm_per_rad, p.limp_home_angle_rad, p.spring_preload_nm, p.airflow_torque_nm,
        p.friction_coulomb_nm,
    )  # fmt: skip
    band = p.preload_band_rad
    inv_band = 1.0 / band if band > 0 else 0.0
    d_amp, d_w, d_phase, d_off = d.amplitude_rad_s2, d.angular_frequency_rad_s, d.phase_rad, d.offset_rad_s2
    stiction = realism.stiction and k_tf > 0
    stick_speed = realism.stiction_speed_rad_s
    j_over_tau = j / realism.stiction_time_constant_s

    def derivatives(t: Any, theta: Any, omega: Any, voltage: Any) -> tuple[Any, Any]:
        offset = theta - theta0
        preload = clip(offset * inv_band, -1.0, 1.0) if band > 0 else sign(offset)
        drive = (
            torque_per_volt * voltage - k_sp * offset - k_pre * preload - damping * omega - t_d
            + j * (d_amp * cos(d_w * t + d_phase) + d_off)
        )  # fmt: skip
        slipping = (drive - k_tf * sign(omega)) * inv_j
        if not stiction:
            return omega, slipping
        # Stuck: friction cancels the drive (up to k_tf) and bleeds off the residual speed.
        hold = drive + j_over_tau * omega
        stuck = (drive - clip(hold, -k_tf, k_tf)) * inv_j
        return omega, select(abs(omega) < stick_speed, stuck, slipping)

    return derivatives


class PlantState(NamedTuple):
    theta_rad: float
    omega_rad_s: float


def spring_torque(theta: Num, params: PlantParams) -> Num:
    """T_sp of eq. (4): the torque the return spring exerts *against* the displacement."""
    sign, clip, _ = _elementwise(theta)
    offset = theta - params.limp_home_angle_rad
    band = params.preload_band_rad
    preload = clip(offset / band, -1.0, 1.0) if band > 0 else sign(offset)
    return params.spring_stiffness_nm_per_rad * offset + params.spring_preload_nm * preload


def derivatives(t: Num, theta: Num, omega: Num, voltage: Num, model: PlantModel) -> tuple[Num, Num]:
    """(d theta/dt, d omega/dt) for floats or numpy arrays."""
    f = model.array_derivatives if isinstance(theta, np.ndarray) else model.scalar_derivatives
    return f(t, theta, omega, voltage)


def rk4_step(t: Num, theta: Num, omega: Num, voltage: Num, h: float, model: PlantModel) -> tuple[Num, Num]:
    """One classical Runge-Kutta step of length h with the voltage held constant."""
    f = model.array_derivatives if isinstance(theta, np.ndarray) else model.scalar_derivatives
    half = 0.5 * h
    a_th, a_om = f(t, theta, omega, voltage)
    b_th, b_om = f(t + half, theta + half * a_th, omega + half * a_om, voltage)
    c_th, c_om = f(t + half, theta + half * b_th, omega + half * b_om, voltage)
    d_th, d_om = f(t + h, theta + h * c_th, omega + h * c_om, voltage)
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


def apply_end_stops(theta_before: float, theta: float, omega: float, realism: Realism) -> tuple[float, float, Impact]:
    """Keep the plate between the mechanical stops; arriving at one is an impact.

    The plate is put back on the stop and rebounds with ``end_stop_restitution`` times
    the impact speed (0 = it stays on the stop). A plate that was already resting on the
    stop and is pushed into it again is in contact, not a new impact.
    """
    if not realism.end_stops:
        return theta, omega, NO_IMPACT
    low, high = realism.end_stop_low_rad, realism.end_stop_high_rad
    if theta < low:
        impact = Impact(-omega, False) if omega < 0 and theta_before > low else NO_IMPACT
        return low, max(-omega * realism.end_stop_restitution, 0.0), impact
    if theta > high:
        impact = Impact(omega, True) if omega > 0 and theta_before < high else NO_IMPACT
        return high, min(-omega * realism.end_stop_restitution, 0.0), impact
    return theta, omega, NO_IMPACT


def applied_voltage(request_v: float, realism: Realism) -> float:
    """The armature voltage the H-bridge can actually apply from the supply."""
    if realism.supply_saturation:
        return _clip_float(request_v, -realism.supply_voltage_v, realism.supply_voltage_v)
    return request_v


def motor_current_a(voltage: float, omega: float, params: PlantParams) -> float:
    """Armature current (inductance neglected, as in the paper): (E_a - k_b n omega) / R_a."""
    return (voltage - params.back_emf_v_s_per_rad * params.gear_ratio * omega) / params.resistance_ohm


def stored_energy_j(theta: Num, omega: Num, params: PlantParams) -> Num:
    """Kinetic plus spring energy; with no input, no load and no disturbance it only falls."""
    _, _, select = _elementwise(theta)
    offset = theta - params.limp_home_angle_rad
    if params.preload_band_rad > 0:
        band = params.preload_band_rad
        inside = abs(offset) <= band
        preload_energy = select(inside, 0.5 * offset * offset / band, abs(offset) - 0.5 * band)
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
    theta_next, omega = rk4_step(t, theta, omega, voltage, h, model)
    theta_next, omega, impact = apply_end_stops(theta, theta_next, omega, model.realism)
    return theta_next, omega, voltage, impact


def on_end_stop(theta: float, realism: Realism) -> bool:
    return realism.end_stops and (theta <= realism.end_stop_low_rad or theta >= realism.end_stop_high_rad)
